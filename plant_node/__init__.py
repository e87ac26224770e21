"""plant_node: the emulated real-time board (2 kHz tick) driving a simulated or real cylinder."""
