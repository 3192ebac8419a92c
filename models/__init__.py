"""PyTorch models (ViSA-Flow encoder, latent action tokenizer, ViVLA policy) and training code.
Imports nothing from ROS."""
