"""The virtual rig: a Zaber device simulator speaking the ASCII protocol on a pty or TCP port,
scenes with exact depth, a renderer, and a virtual camera riding the simulated stage."""
