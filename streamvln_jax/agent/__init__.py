"""streamvln_jax.agent"""
