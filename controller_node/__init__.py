"""controller_node: the remote PC running the paper's 2DOF PID at its own period."""
