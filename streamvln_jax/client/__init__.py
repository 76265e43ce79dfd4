"""streamvln_jax.client"""
