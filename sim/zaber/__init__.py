"""The simulated Zaber device: motion, the command interpreter, the pty/TCP transports and
``ZaberSimulator``."""
