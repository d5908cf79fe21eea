"""torch.compile with a silent fallback to eager mode (msm_plugin.utils.compile)."""
import torch
from torch import nn

from msm_plugin.utils.compile import CompiledForward
from helpers.tiny_model import random_input, tiny_msmformer


class _Affine(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)

    def forward(self, x):
        return self.lin(x)


def _failing_compile(exc):
    """A torch.compile whose compiled callable raises ``exc`` (as Inductor does without a C compiler)."""
    calls = []

    def fake_compile(module, **kwargs):
        calls.append(kwargs)

        def compiled(*args, **kw):
            raise exc

        return compiled

    return fake_compile, calls


def test_failed_compiled_call_falls_back_to_eager_once(monkeypatch):
    fake, calls = _failing_compile(RuntimeError("InvalidCxxCompiler: no working C++ compiler found"))
    monkeypatch.setattr(torch, "compile", fake)
    mod = _Affine()
    fwd = CompiledForward(module=mod, name="affine")
    x = torch.randn(4, 3)
    torch.testing.assert_close(fwd(x), mod(x))
    assert fwd.failed.startswith("RuntimeError: InvalidCxxCompiler")
    torch.testing.assert_close(fwd(x + 1), mod(x + 1))
    assert len(calls) == 1  # not retried after the failure


def test_compile_itself_raising_falls_back(monkeypatch):
    def raising(module, **kwargs):
        raise ImportError("no inductor")

    monkeypatch.setattr(torch, "compile", raising)
    mod = _Affine()
    fwd = CompiledForward(module=mod)
    x = torch.randn(2, 3)
    torch.testing.assert_close(fwd(x), mod(x))
    assert "ImportError" in fwd.failed


def test_working_compile_is_used(monkeypatch):
    used = []

    def fake_compile(module, **kwargs):
        def compiled(*args):
            used.append(True)
            return module(*args) * 0 + 7.0  # marks that the compiled callable produced it

        return compiled

    monkeypatch.setattr(torch, "compile", fake_compile)
    fwd = CompiledForward(module=_Affine())
    assert torch.all(fwd(torch.randn(2, 3)) == 7.0) and used and fwd.failed is None


def test_msmformer_compile_backbone_keeps_keys_and_outputs(monkeypatch):
    fake, calls = _failing_compile(RuntimeError("compiler missing"))
    monkeypatch.setattr(torch, "compile", fake)
    plain, compiled = tiny_msmformer(), tiny_msmformer(compile_backbone=True)
    assert list(plain.state_dict()) == list(compiled.state_dict())
    inputs = [random_input(32, 32)]
    plain.eval(), compiled.eval()
    with torch.no_grad():
        a, b = plain(inputs)[0], compiled(inputs)[0]
    assert len(calls) == 1 and compiled._compiled_backbone.failed
    torch.testing.assert_close(a["label_map"], b["label_map"])
    torch.testing.assert_close(a["confidence"], b["confidence"])
    # training never goes through the compiled backbone
    compiled.train()
    compiled._compiled_backbone.failed = None
    out = compiled._decode(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))
    assert "pred_masks" in out and len(calls) == 1
