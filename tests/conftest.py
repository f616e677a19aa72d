import os

import torch

# Two cores are shared by the whole suite; keep torch from oversubscribing them.
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import yaml  # noqa: E402

CONF = Path(__file__).resolve().parents[1] / "conf"


@pytest.fixture
def one_thread():
    """One torch thread for the test: the lab's tensors are tiny, extra threads only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def experiment_config(i: int) -> dict:
    """conf/experiment/<i>.yaml as a dict."""
    return yaml.safe_load((CONF / "experiment" / f"{i}.yaml").read_text())
