"""msm_plugin.utils.precision: which precision "fp32" / "bf16" / "auto" becomes, on CPUs with
and without native bf16 (the detection simulated), and the training setting train.amp."""
import logging

import pytest
import torch

from msm_plugin.utils import precision as P
from msm_plugin.utils.errors import UserInputError


@pytest.fixture
def cpu_caps(monkeypatch):
    """Simulate ``torch.cpu.get_capabilities()`` of a CPU (no env override, no cache)."""
    monkeypatch.delenv("MSM_BF16_NATIVE", raising=False)
    monkeypatch.setattr(P, "_CACHE", {})
    monkeypatch.setattr(P, "_warned", set())

    def set_caps(**flags):
        caps = {"cpu_name": "Simulated CPU", "avx512_f": True, "amx_bf16": False, "avx512_bf16": False, **flags}
        monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: caps)
        monkeypatch.setattr(P, "_CACHE", {})  # the detection is cached per process

    return set_caps


def test_auto_is_fp32_on_a_cpu_without_native_bf16(cpu_caps):
    cpu_caps()  # AVX-512 but neither bf16 flag (a Zen 2-like or Skylake-like CPU)
    r = P.resolve_precision("auto", "cpu")
    assert (r.name, r.native, r.dtype) == ("fp32", False, torch.float32)
    assert "no native bf16" in r.reason and "Simulated CPU" in r.reason


@pytest.mark.parametrize("flag", ["amx_bf16", "avx512_bf16"])
def test_auto_is_bf16_where_either_flag_is_present(cpu_caps, flag):
    cpu_caps(**{flag: True})
    r = P.resolve_precision("auto", "cpu")
    assert (r.name, r.native, r.dtype) == ("bf16", True, torch.bfloat16)
    assert flag in r.reason


def test_detection_falls_back_to_proc_cpuinfo_without_get_capabilities(cpu_caps, monkeypatch):
    monkeypatch.delattr(torch.cpu, "get_capabilities", raising=False)
    monkeypatch.setattr(P, "_cpuinfo_flags", lambda: {"avx2", "avx512f", "avx512_bf16"})
    assert P.bf16_support("cpu").native
    monkeypatch.setattr(P, "_CACHE", {})
    monkeypatch.setattr(P, "_cpuinfo_flags", lambda: {"avx2", "avx512f"})
    assert not P.bf16_support("cpu").native


def test_the_environment_override_wins(cpu_caps, monkeypatch):
    cpu_caps(avx512_bf16=True)
    monkeypatch.setenv("MSM_BF16_NATIVE", "0")
    assert P.resolve_precision("auto").name == "fp32"
    monkeypatch.setenv("MSM_BF16_NATIVE", "1")
    assert P.resolve_precision("auto").name == "bf16"


def test_explicit_bf16_without_native_support_runs_with_one_warning(cpu_caps, caplog):
    cpu_caps()
    with caplog.at_level(logging.WARNING, logger="msm_plugin.utils.precision"):
        first = P.resolve_precision("bf16", "cpu")
        second = P.resolve_precision("bf16", "cpu")
    assert first.name == second.name == "bf16" and not first.native
    assert "emulated" in first.reason
    warnings = [r for r in caplog.records if "no native bf16" in r.getMessage()]
    assert len(warnings) == 1 and "slower" in warnings[0].getMessage()


def test_fp32_is_fp32_everywhere(cpu_caps):
    cpu_caps(amx_bf16=True)
    assert P.resolve_precision("fp32").name == "fp32"


@pytest.mark.parametrize("bad", ["bf17", "float32", "", None])
def test_a_bad_value_names_the_setting(bad):
    with pytest.raises(UserInputError, match=r"my\.setting=.*expected one of fp32, bf16, auto"):
        P.resolve_precision(bad, "cpu", where="my.setting")


def test_train_amp_values(cpu_caps):
    cpu_caps()
    assert P.resolve_train_amp("fp32").name == "fp32"
    assert P.resolve_train_amp("auto").name == "fp32"
    assert P.resolve_train_amp("bf16").name == "bf16"
    # the older dict form: enabled means bf16 on a CPU
    assert P.resolve_train_amp({"enabled": False}).name == "fp32"
    assert P.resolve_train_amp({"enabled": True}).name == "bf16"
    cpu_caps(avx512_bf16=True)
    assert P.resolve_train_amp("auto").name == "bf16"
    with pytest.raises(UserInputError, match="train.amp=fp16 needs a CUDA device"):
        P.resolve_train_amp("fp16", "cpu")
    with pytest.raises(UserInputError, match="train.amp='half'"):
        P.resolve_train_amp("half", "cpu")


def test_autocast_dtype_reads_the_running_autocast():
    assert P.autocast_dtype("cpu") is None
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert P.autocast_dtype("cpu") == torch.bfloat16
        with torch.autocast("cpu", enabled=False):
            assert P.autocast_dtype("cpu") is None


def test_describe_cpu_names_the_cpu_and_its_bf16(cpu_caps):
    cpu_caps(avx512_bf16=True)
    line = P.describe_cpu()
    assert "bf16 native" in line and "avx512_bf16" in line
    cpu_caps()
    assert "bf16 NOT native" in P.describe_cpu()
