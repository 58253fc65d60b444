"""Subcommands of the ``distil-jax`` CLI, one module each (see :mod:`distil_jax.cli`)."""
