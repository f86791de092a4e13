"""Import mjxevo before any test imports JAX, so its XLA CPU settings apply (mjxevo/__init__.py)."""

import mjxevo  # noqa: F401
