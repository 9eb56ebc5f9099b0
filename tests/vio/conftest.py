"""VIO tests run their small dense algebra on one BLAS thread (the machine is shared)."""

from __future__ import annotations

import pytest

from companion.vio.threads import limit_blas_threads


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread():
    limit_blas_threads(1)
    yield
