"""ilvm_jax: the Implicit Latent Variable Model (Casas et al., ECCV 2020) in JAX/Flax."""
__version__ = "0.1.0"
