"""Adapters from the pure JAX envs to other APIs."""
