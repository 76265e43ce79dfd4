"""streamvln_jax.text"""
