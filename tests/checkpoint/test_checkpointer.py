"""Checkpointer: atomic writes, plain/wrapped state_dicts, weights_only, last_checkpoint,
strict loading, unreadable files, resume past a truncated checkpoint, a full disk."""
import errno
import os
import pickle

import pytest
import torch
from torch import nn

from msm_plugin.checkpoint import (
    CheckpointMismatchError,
    Checkpointer,
    CheckpointReadError,
    NoSpaceLeftError,
    UnsafeCheckpointError,
    load_checkpoint_file,
    remove_stale_temporaries,
)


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
    import stat

    from msm_plugin.checkpoint.atomic import atomic_write

    path = tmp_path / "x.pth"
    atomic_write(str(path), lambda f: f.write(b"abc"))
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask
    assert path.read_bytes() == b"abc"


# ---------------------------------------------------------------- strict loading
class _Wider(nn.Module):
    """_Net with another hidden width: every tensor but head.bias has another shape."""

    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(3, 6)
        self.head = nn.Linear(6, 2)


def test_loading_is_strict_and_lists_every_mismatch(tmp_path):
    path = tmp_path / "wide.pth"
    torch.save({"model": _Wider().state_dict()}, path)
    net = _filled(0.0)
    with pytest.raises(CheckpointMismatchError) as e:
        Checkpointer(net).load(str(path))
    assert [k for k, _, _ in e.value.shape_mismatches] == ["backbone.bias", "backbone.weight", "head.weight"]
    assert "backbone.weight: (6, 3) vs (4, 3)" in e.value.details()
    assert "\n" not in e.value.headline() and str(path) in e.value.headline()
    assert all(torch.equal(p, torch.zeros_like(p)) for p in net.parameters())  # nothing loaded

    extra = {"model": {**_filled(1.0).state_dict(), "extra.weight": torch.zeros(1)}}
    torch.save(extra, path)
    with pytest.raises(CheckpointMismatchError, match="1 unexpected"):
        Checkpointer(net).load(str(path))


def test_non_strict_loads_what_fits_and_warns(tmp_path, caplog):
    wide = _Wider()
    with torch.no_grad():
        wide.head.bias.fill_(7.0)
    path = tmp_path / "wide.pth"
    torch.save({"model": wide.state_dict()}, path)
    net = _filled(0.0)
    with caplog.at_level("INFO", logger="msm_plugin.checkpoint.checkpointer"):
        Checkpointer(net, strict=False).load(str(path))
    assert torch.equal(net.head.bias, torch.full((2,), 7.0))  # the one tensor that fits
    assert torch.equal(net.backbone.weight, torch.zeros(4, 3))
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "3 tensors of another shape" in warnings[0]


def test_a_backbone_only_file_loads_its_backbone_strictly(tmp_path):
    backbone = {k: v for k, v in _filled(2.0).state_dict().items() if k.startswith("backbone.")}
    path = tmp_path / "backbone.pth"
    torch.save({"model": backbone, "__meta__": {"backbone_only": True}}, path)
    net = _filled(0.0)
    Checkpointer(net).load(str(path))
    assert torch.equal(net.backbone.weight, torch.full((4, 3), 2.0)) and torch.equal(net.head.weight, torch.zeros(2, 4))
    torch.save({"model": backbone}, path)  # without the mark it is refused
    with pytest.raises(CheckpointMismatchError, match="2 missing"):
        Checkpointer(_filled(0.0)).load(str(path))
    Checkpointer(net).load(str(path), backbone_only=True)  # unless the caller asks for it


def test_the_mismatch_names_the_config_beside_the_checkpoint_without_running_it(tmp_path):
    """A config.yaml beside a (downloaded) checkpoint, or a .py named in its __meta__, is named
    in the hint but never loaded or built: both would run code the user did not choose."""
    run = tmp_path / "run"
    run.mkdir()
    marker_yaml, marker_py = tmp_path / "ran_yaml", tmp_path / "ran_py"
    (run / "config.yaml").write_text(f"model:\n  _target_: os.makedirs\n  name: {marker_yaml}\n")
    (run / "evil.py").write_text(f"import os\nos.makedirs({str(marker_py)!r})\n")
    meta = {"config": str(run / "evil.py")}
    torch.save({"model": nn.Linear(3, 5).state_dict(), "__meta__": meta}, run / "model_final.pth")
    with pytest.raises(CheckpointMismatchError) as e:
        Checkpointer(nn.Linear(3, 2)).load(str(run / "model_final.pth"))
    assert not marker_yaml.exists() and not marker_py.exists()
    assert f"Its run's config may be {run / 'evil.py'} or {run / 'config.yaml'} (not loaded" in e.value.headline()
    (run / "config.yaml").unlink()
    (run / "evil.py").unlink()
    with pytest.raises(CheckpointMismatchError) as e:  # nothing there: no hint
        Checkpointer(nn.Linear(3, 2)).load(str(run / "model_final.pth"))
    assert "config may be" not in str(e.value)


# ---------------------------------------------------------------- unreadable files
def _truncated(tmp_path, name="cut.pth", keep=0.5):
    path = tmp_path / name
    torch.save({"model": _filled(1.0).state_dict(), "iteration": 3}, path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.mark.parametrize("keep", [0.0, 0.02, 0.5, 0.98])
def test_a_truncated_file_is_named_in_one_line(tmp_path, keep):
    path = _truncated(tmp_path, keep=keep)
    with pytest.raises(CheckpointReadError) as e:
        load_checkpoint_file(str(path))
    assert str(e.value).startswith(f"{path}: not a readable PyTorch checkpoint") and "\n" not in str(e.value)
    assert "truncated or corrupted" in str(e.value)


class _Hostile:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > hostile_ran.txt",))


def test_a_hostile_pickle_is_refused_naming_the_global(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "hostile.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "x": _Hostile()}, path)
    with pytest.raises(UnsafeCheckpointError) as e:
        Checkpointer(_filled(0.0)).load(str(path))
    assert str(e.value).startswith(f"{path}: holds a pickled Python object (")
    assert "system" in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, pickle.UnpicklingError)
    assert not (tmp_path / "hostile_ran.txt").exists()


# ---------------------------------------------------------------- resume
def _three_checkpoints(tmp_path):
    ckpt = Checkpointer(_filled(1.0), str(tmp_path), save_to_disk=True, optimizer=torch.optim.SGD(_filled(0).parameters(), lr=0.1))
    for i, value in [(4, 1.0), (9, 2.0)]:
        ckpt.model = _filled(value)
        ckpt.save(f"model_{i:07d}", iteration=i)
        os.utime(tmp_path / f"model_{i:07d}.pth", ns=(i * 10**9, i * 10**9))  # distinct mtimes
    return ckpt


def test_resume_skips_a_truncated_last_checkpoint(tmp_path, caplog):
    _three_checkpoints(tmp_path)
    last = tmp_path / "model_0000009.pth"
    last.write_bytes(last.read_bytes()[:100])
    net = _filled(0.0)
    with caplog.at_level("WARNING", logger="msm_plugin.checkpoint.checkpointer"):
        extra = Checkpointer(net, str(tmp_path)).resume_or_load("", resume=True)
    assert extra["iteration"] == 4 and torch.equal(net.head.weight, torch.ones(2, 4))
    text = caplog.text
    assert f"Cannot resume from {last}: not a readable PyTorch checkpoint" in text
    assert f"Resumed from {tmp_path / 'model_0000004.pth'}, the newest intact checkpoint" in text


def test_resume_with_no_intact_checkpoint_names_the_files(tmp_path):
    _three_checkpoints(tmp_path)
    for name in ["model_0000004.pth", "model_0000009.pth"]:
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(CheckpointReadError) as e:
        Checkpointer(_filled(0.0), str(tmp_path)).resume_or_load("", resume=True)
    assert f"no intact checkpoint in {tmp_path}" in str(e.value)
    assert "model_0000009.pth" in str(e.value) and "model_0000004.pth" in str(e.value)


# ---------------------------------------------------------------- full disk, stale temporaries
@pytest.mark.parametrize(
    "error",
    [
        OSError(errno.ENOSPC, "No space left on device"),
        RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598"),
    ],
    ids=["ENOSPC", "torch-writer"],
)
def test_a_full_disk_names_the_file_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch, error):
    ckpt = Checkpointer(_filled(1.0), str(tmp_path), save_to_disk=True)
    ckpt.save("model_0000004", iteration=4)

    def full(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise error

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(NoSpaceLeftError) as e:
        ckpt.save("model_0000009", iteration=9)
    monkeypatch.undo()
    assert str(e.value).startswith(f"no space left writing {tmp_path / 'model_0000009.pth'} (")
    assert f"the last checkpoint, {tmp_path / 'model_0000004.pth'}, is intact" in str(e.value)
    assert "--resume" in str(e.value) and e.value.errno == errno.ENOSPC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last_checkpoint", "model_0000004.pth"]
    assert Checkpointer(_filled(0.0), str(tmp_path)).resume_or_load("", resume=True)["iteration"] == 4


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    stale = [".model_0000004.pth.k2j_9x8a.tmp", ".last_checkpoint.abcdefgh.tmp", ".model_final.pth.0a1b2c3d.tmp"]
    kept = ["model_0000004.pth", ".notes.txt.abcdefgh.tmp", "x.pth.abcdefgh.tmp", ".model_0000004.pth.short.tmp", "data.tmp"]
    for name in stale + kept:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / stale[0]).write_bytes(b"x")
    removed = remove_stale_temporaries(str(tmp_path))
    assert sorted(os.path.basename(p) for p in removed) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(kept + ["sub"])
    assert (tmp_path / "sub" / stale[0]).exists()
