"""The control law: the paper's 2DOF PID (`pid2dof`) and the reference profiles it tracks."""
