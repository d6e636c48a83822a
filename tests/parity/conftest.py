"""Parity tests need PyTorch and transformers (`make test-parity`); skipped when absent."""

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
