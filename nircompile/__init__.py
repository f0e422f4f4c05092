"""nircompile: compile trained snnTorch spiking networks to Loihi-2-style fixed point."""

__version__ = "0.1.0"
