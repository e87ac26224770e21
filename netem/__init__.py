"""netem: the user-space latency shim between plant and controller (gamma-distributed RTT)."""
