"""`--device` everywhere: one spelling, clear errors, and the CLI refuses a bad device before reading data."""
from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from ptrl.cli import app
from ptrl.device import resolve_device
from ptrl.errors import ConfigError


def test_spellings_resolve():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device(None) == resolve_device("auto")


@pytest.mark.parametrize("bad", ["gpu", "cuda0", "cuda:-1", "tpu", ""])
def test_unknown_spellings_name_the_field(bad):
    with pytest.raises(ConfigError, match="unknown device") as info:
        resolve_device(bad)
    assert "field 'device'" in str(info.value) and "cuda:N" in str(info.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("name", ["cuda", "cuda:1"])
def test_cuda_without_a_gpu_is_a_clear_error(name):
    with pytest.raises(ConfigError, match="no usable CUDA device"):
        resolve_device(name)


@pytest.mark.parametrize("command", [["train-iql", "-d", "missing.npz", "-t", "hopper", "-o", "out"],
                                     ["train-reward", "--model", "mr", "-d", "missing.npz", "--prefs", "p.npz",
                                      "-o", "out"]])
def test_cli_rejects_a_bad_device_before_reading_anything(command, tmp_path):
    res = CliRunner().invoke(app, [*command, "--device", "gpu"])
    assert res.exit_code != 0 and isinstance(res.exception, ConfigError)  # `ptrl` prints it as one error line
    assert "unknown device" in str(res.exception) and "missing.npz" not in str(res.exception)


def test_pipeline_config_checks_the_device(tmp_path):
    from ptrl.pipeline.config import config_from_dict

    cfg = config_from_dict({"dataset": {"path": "x.npz"}, "device": "gpu"})
    with pytest.raises(ConfigError, match="unknown device"):
        cfg.validate()
