"""v2r.runtime.device: --device auto|cpu|cuda (the CPU path is the one these tests check)."""

from __future__ import annotations

import pytest
import torch

from v2r.runtime.device import current, resolve_device, use
from v2r.errors import InputError

from conftest import cli_one_line_error


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(InputError, match="auto, cpu, cuda"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA GPU"):
            resolve_device("cuda")
    assert current() == torch.device("cpu")
    with use(torch.device("cpu")) as d:
        assert current() == d


def test_cli_device_errors_are_one_line(small_case_dir, tmp_path):
    assert "'tpu' is not one of auto, cpu, cuda" in cli_one_line_error(
        ["register", str(small_case_dir), "--device", "tpu", "--out", str(tmp_path / "o")])
    if not torch.cuda.is_available():
        assert "no CUDA GPU" in cli_one_line_error(
            ["register", str(small_case_dir), "--device", "cuda", "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_the_network_follows_its_device(small_case):
    """The network's inputs go where its weights are; on the CPU the matches are unchanged."""
    import copy

    import numpy as np

    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.inputs import prepare_inputs
    from v2r.amortized.register import network_matches
    from v2r.amortized.settings import AmortizedSettings

    net = load_network()
    x = prepare_inputs(small_case, net.settings.inputs, 0)
    a = network_matches(net, x, AmortizedSettings())
    # Weights on another device (torch's "meta" device exists on every machine): every input
    # tensor the matcher is given is there too. On the CPU the matches are as before.
    seen = []

    class Stop(Exception):
        pass

    def record(t):
        seen.extend(v.device.type for v in vars(t).values() if isinstance(v, torch.Tensor))
        raise Stop

    meta = copy.deepcopy(net).to("meta")  # a copy: load_network keeps the one it loaded
    meta.match = record
    with pytest.raises(Stop):
        network_matches(meta, x, AmortizedSettings())
    assert seen and set(seen) == {"meta"}, seen
    b = network_matches(copy.deepcopy(net).to(resolve_device("cpu")), x, AmortizedSettings())
    np.testing.assert_array_equal(a.model_points, b.model_points)
    np.testing.assert_array_equal(a.confidence, b.confidence)
