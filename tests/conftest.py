import pytest
import torch

torch.set_num_threads(1)  # small tensors on 2 shared cores run faster on one thread


@pytest.fixture
def f64():
    return dict(dtype=torch.float64, device="cpu")
