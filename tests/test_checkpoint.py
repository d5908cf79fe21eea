"""Checkpointer: atomic writes, plain/wrapped state_dicts, weights_only, last_checkpoint."""
import pickle

import pytest
import torch
from torch import nn

from msm_plugin.checkpoint import Checkpointer


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(3, 4)
        self.head = nn.Linear(4, 2)


class _Opaque:
    """A custom class: torch.load(weights_only=True) must refuse to unpickle it."""

    def __init__(self):
        self.value = 3


def _filled(value: float) -> _Net:
    net = _Net()
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(value)
    return net


def test_save_then_resume_restores_model_and_checkpointables(tmp_path):
    net = _filled(1.0)
    opt = torch.optim.SGD(net.parameters(), lr=0.5, momentum=0.9)
    Checkpointer(net, str(tmp_path), optimizer=opt, save_to_disk=True).save("model_0000001", iteration=1)
    assert (tmp_path / "last_checkpoint").read_text() == "model_0000001.pth"

    other = _filled(0.0)
    other_opt = torch.optim.SGD(other.parameters(), lr=0.1, momentum=0.9)
    ckpt = Checkpointer(other, str(tmp_path), optimizer=other_opt)
    assert ckpt.has_checkpoint()
    extra = ckpt.resume_or_load("", resume=True)
    assert extra["iteration"] == 1
    assert all(torch.equal(p, torch.ones_like(p)) for p in other.parameters())
    assert other_opt.param_groups[0]["lr"] == 0.5


def test_load_without_resume_loads_weights_only_not_optimizer(tmp_path):
    net = _filled(2.0)
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    Checkpointer(net, str(tmp_path), optimizer=opt, save_to_disk=True).save("m")
    other = _filled(0.0)
    other_opt = torch.optim.SGD(other.parameters(), lr=0.1)
    Checkpointer(other, str(tmp_path / "elsewhere"), optimizer=other_opt).resume_or_load(
        str(tmp_path / "m.pth"), resume=False
    )
    assert all(torch.equal(p, torch.full_like(p, 2.0)) for p in other.parameters())
    assert other_opt.param_groups[0]["lr"] == 0.1


@pytest.mark.parametrize("layout", ["plain", "model", "state_dict", "ddp_prefix"])
def test_loads_plain_and_wrapped_state_dicts(tmp_path, layout):
    sd = _filled(3.0).state_dict()
    if layout == "model":
        sd = {"model": sd, "iteration": 5}
    elif layout == "state_dict":
        sd = {"state_dict": sd, "epoch": 2}
    elif layout == "ddp_prefix":
        sd = {"module." + k: v for k, v in sd.items()}
    path = tmp_path / "weights.pth"
    torch.save(sd, path)
    net = _filled(0.0)
    Checkpointer(net).load(str(path))
    assert all(torch.equal(p, torch.full_like(p, 3.0)) for p in net.parameters())


def test_weights_only_is_explicit(tmp_path):
    path = tmp_path / "with_object.pth"
    torch.save({"model": _filled(4.0).state_dict(), "meta": _Opaque()}, path)
    with pytest.raises(pickle.UnpicklingError, match="weights_only=False"):
        Checkpointer(_filled(0.0)).load(str(path))
    net = _filled(0.0)
    extra = Checkpointer(net, weights_only=False).load(str(path))
    assert extra["meta"].value == 3
    assert all(torch.equal(p, torch.full_like(p, 4.0)) for p in net.parameters())


def test_pkl_needs_weights_only_false(tmp_path):
    path = tmp_path / "w.pkl"
    with open(path, "wb") as f:
        pickle.dump({"model": {k: v.numpy() for k, v in _filled(5.0).state_dict().items()}}, f)
    with pytest.raises(ValueError, match="weights_only=False"):
        Checkpointer(_filled(0.0)).load(str(path))
    net = _filled(0.0)
    Checkpointer(net, weights_only=False).load(str(path))
    assert all(torch.equal(p, torch.full_like(p, 5.0)) for p in net.parameters())


def test_interrupted_write_leaves_previous_checkpoint_loadable(tmp_path, monkeypatch):
    ckpt = Checkpointer(_filled(1.0), str(tmp_path), save_to_disk=True)
    ckpt.save("model_0000000", iteration=0)

    real_save = torch.save

    def crash_half_way(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        f.truncate(f.tell() // 2)  # half the bytes are on disk when the "crash" happens
        raise KeyboardInterrupt("killed while writing")

    ckpt.model = _filled(9.0)
    monkeypatch.setattr(torch, "save", crash_half_way)
    with pytest.raises(KeyboardInterrupt):
        ckpt.save("model_0000000", iteration=1)  # overwriting the same name
    with pytest.raises(KeyboardInterrupt):
        ckpt.save("model_0000001", iteration=1)  # a new name
    monkeypatch.undo()

    assert sorted(p.name for p in tmp_path.iterdir()) == ["last_checkpoint", "model_0000000.pth"]
    assert (tmp_path / "last_checkpoint").read_text() == "model_0000000.pth"
    net = _filled(0.0)
    extra = Checkpointer(net, str(tmp_path)).resume_or_load("", resume=True)
    assert extra["iteration"] == 0
    assert all(torch.equal(p, torch.ones_like(p)) for p in net.parameters())


def test_only_main_process_saves_by_default_and_missing_file_errors(tmp_path):
    ckpt = Checkpointer(_filled(1.0), str(tmp_path))
    assert ckpt.save_to_disk  # single process = main process
    assert not ckpt.has_checkpoint()
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        ckpt.load(str(tmp_path / "missing.pth"))


def test_non_dict_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), path)
    with pytest.raises(ValueError, match="tensor.pth"):
        Checkpointer(_filled(0.0)).load(str(path))


def test_checkpoint_files_get_the_usual_mode(tmp_path):
    import os
    import stat

    from msm_plugin.checkpoint.atomic import atomic_write

    path = tmp_path / "x.pth"
    atomic_write(str(path), lambda f: f.write(b"abc"))
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask
    assert path.read_bytes() == b"abc"
