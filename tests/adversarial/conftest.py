from __future__ import annotations

import pytest

from tests.adversarial.samples import Samples, build_samples


@pytest.fixture(scope="session")
def samples(tmp_path_factory: pytest.TempPathFactory) -> Samples:
    return build_samples(tmp_path_factory.mktemp("adversarial") / "samples")
