import pytest
import torch

torch.set_num_threads(1)  # small tensors on 2 shared cores run faster on one thread


@pytest.fixture
def f64():
    return dict(dtype=torch.float64, device="cpu")


@pytest.fixture(autouse=True)
def seeded():
    """Every test's random inputs come from the same seed, so that a failure reproduces."""
    torch.manual_seed(0)
