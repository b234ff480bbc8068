"""The motion prior of latent primitives: encoders, implicit-in-time decoder, checkpoints."""
