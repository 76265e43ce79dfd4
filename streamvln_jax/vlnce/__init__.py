"""The VLN-CE layer: what R2R-CE / RxR-CE define, independent of any model or simulator back-end.

Episode files, results files, the metrics, camera and pose maths in Habitat's conventions, and the action ids.
Stdlib + NumPy only and Python 3.9 compatible: the simulator, the trainer's data collection, the JAX runner, the
server and the JAX-free Habitat worker all build on it, and nothing here imports JAX or any other package of
this project except `streamvln_jax.errors`.
"""
