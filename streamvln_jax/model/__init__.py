"""streamvln_jax.model"""
