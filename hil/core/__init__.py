"""Layer 1, the ground: errors, clocks, real-time scheduling, JSON helpers, the spec grammar
and the plug-in loader. Imports nothing of hil (docs/architecture.md)."""
