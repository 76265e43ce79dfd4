"""streamvln_jax.data"""
