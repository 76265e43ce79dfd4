"""streamvln_jax.train"""
