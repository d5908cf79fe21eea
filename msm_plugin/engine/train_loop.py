"""The training loop: ``TrainerBase`` runs iterations and calls hooks; ``SimpleTrainer``
does one step of forward, loss sum, backward, optional clipping and an optimizer step."""
import logging
import time
import weakref
from typing import Any, Dict, Iterable, List, Mapping, Optional

import numpy as np
import torch
from torch import nn

from ..utils import comm
from ..utils.env import seed_all_rng
from ..utils.errors import UserFacingError
from ..utils.events import EventStorage, get_event_storage

logger = logging.getLogger(__name__)


class HookBase:
    """A hook is called around training and each step; ``self.trainer`` is set on registration.

    ``state_dict``/``load_state_dict`` let a hook keep state in the trainer's checkpoint.
    """

    trainer: "TrainerBase" = None

    def before_train(self) -> None:
        pass

    def after_train(self) -> None:
        pass

    def before_step(self) -> None:
        pass

    def after_step(self) -> None:
        pass

    def state_dict(self) -> Dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        pass


class TrainerBase:
    """Runs ``run_step`` for iterations [start_iter, max_iter) with hooks around it.

    ``iter`` is the iteration being run (``max_iter`` once training has finished).
    """

    def __init__(self):
        self._hooks: List[HookBase] = []
        self.iter: int = 0
        self.start_iter: int = 0
        self.max_iter: int = 0
        self.storage: Optional[EventStorage] = None

    def register_hooks(self, hooks: Iterable[Optional[HookBase]]) -> None:
        """Append hooks (None entries are skipped); they run in the order given."""
        for h in hooks:
            if h is None:
                continue
            if not isinstance(h, HookBase):
                raise TypeError(f"register_hooks: {h!r} is not a HookBase")
            h.trainer = weakref.proxy(self)  # hooks must not keep the trainer alive
            self._hooks.append(h)

    def train(self, start_iter: int, max_iter: int) -> None:
        """Run iterations ``start_iter`` .. ``max_iter - 1``."""
        logger.info(f"Starting training from iteration {start_iter}")
        self.iter = self.start_iter = start_iter
        self.max_iter = max_iter
        with EventStorage(start_iter) as self.storage:
            try:
                self.before_train()
                for self.iter in range(start_iter, max_iter):
                    self.before_step()
                    self.run_step()
                    self.after_step()
                self.iter = max(start_iter, max_iter)  # after_train sees iter == max_iter
            except UserFacingError as e:  # e.g. a full disk: the message says what to do
                logger.error(f"Training stopped at iteration {self.iter}: {e.headline()}")
                raise
            except Exception:
                logger.exception("Exception during training:")
                raise
            finally:
                self.after_train()

    def before_train(self) -> None:
        for h in self._hooks:
            h.before_train()

    def after_train(self) -> None:
        self.storage.iter = self.iter
        for h in self._hooks:
            h.after_train()

    def before_step(self) -> None:
        self.storage.iter = self.iter
        for h in self._hooks:
            h.before_step()

    def after_step(self) -> None:
        for h in self._hooks:
            h.after_step()

    def run_step(self) -> None:
        raise NotImplementedError

    def state_dict(self) -> Dict[str, Any]:
        hooks = {}
        for h in self._hooks:
            state = h.state_dict()
            if state:
                hooks[type(h).__qualname__] = state
        return {"iteration": self.iter, "hooks": hooks}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.iter = int(state_dict["iteration"])
        for name, state in state_dict.get("hooks", {}).items():
            matching = [h for h in self._hooks if type(h).__qualname__ == name]
            if not matching:
                logger.warning(f"Checkpoint has state for hook {name!r}, which is not registered")
            for h in matching:
                h.load_state_dict(state)


def _set_start_iter(data_loader: Any, start_iter: int) -> bool:
    """Tell the loader (or its sampler / dataset) which iteration comes first."""
    for obj in (
        data_loader,
        getattr(data_loader, "batch_sampler", None),
        getattr(data_loader, "sampler", None),
        getattr(data_loader, "dataset", None),
    ):
        if obj is not None and callable(getattr(obj, "set_start_iter", None)):
            obj.set_start_iter(start_iter)
            return True
    return False


class SimpleTrainer(TrainerBase):
    """One step: next batch, forward to a loss dict, sum, backward, clip, optimizer step.

    Args:
        model: in train mode, ``model(batch: list[dict]) -> dict[str, scalar Tensor]``.
        data_loader: an iterable of batches, iterated without end. If it (or its
            ``batch_sampler``, ``sampler`` or ``dataset``) has ``set_start_iter(i)``, it is
            called with the first iteration, so a resumed run sees the same batches.
        optimizer: the optimizer.
        amp: run forward under ``torch.autocast`` on the model's device type.
        amp_dtype: autocast dtype; None: float16 on CUDA (with a GradScaler), bfloat16 on CPU.
        clip_grad_norm: if given, clip the gradient norm of the whole model to this value.
        seed: if given, every RNG is reseeded from (seed, rank, iteration) before each
            step, so random numbers depend on the iteration only and resuming is exact.
    """

    def __init__(
        self,
        model: nn.Module,
        data_loader: Iterable,
        optimizer: torch.optim.Optimizer,
        *,
        amp: bool = False,
        amp_dtype: Optional[torch.dtype] = None,
        clip_grad_norm: Optional[float] = None,
        seed: Optional[int] = None,
    ):
        super().__init__()
        model.train()
        self.model = model
        self.data_loader = data_loader
        self._data_loader_iter = None
        self.optimizer = optimizer
        self.clip_grad_norm = clip_grad_norm
        self.seed = seed
        self.device_type = next(model.parameters()).device.type
        self.amp = amp
        if amp_dtype is None:
            amp_dtype = torch.float16 if self.device_type == "cuda" else torch.bfloat16
        self.amp_dtype = amp_dtype
        self.grad_scaler = None
        if amp and amp_dtype == torch.float16:
            self.grad_scaler = torch.amp.GradScaler(self.device_type)

    def train(self, start_iter: int, max_iter: int) -> None:
        if not _set_start_iter(self.data_loader, start_iter) and start_iter > 0:
            logger.warning(
                "The data loader has no set_start_iter(): a resumed run starts its data "
                "from the beginning instead of where the stopped run left off."
            )
        self._data_loader_iter = iter(self.data_loader)
        super().train(start_iter, max_iter)

    def _reseed(self) -> None:
        mixed = np.random.SeedSequence([self.seed, comm.get_rank(), self.iter]).generate_state(1)
        seed_all_rng(int(mixed[0]) % (2**31))

    def run_step(self) -> None:
        if not self.model.training:
            raise RuntimeError("SimpleTrainer: the model is in eval mode during training")
        if self.seed is not None:
            self._reseed()
        start = time.perf_counter()
        data = next(self._data_loader_iter)
        data_time = time.perf_counter() - start

        with torch.autocast(device_type=self.device_type, dtype=self.amp_dtype, enabled=self.amp):
            loss_dict = self.model(data)
        if isinstance(loss_dict, torch.Tensor):
            loss_dict = {"total_loss": loss_dict}
        if not isinstance(loss_dict, Mapping) or not loss_dict:
            raise TypeError(
                f"The model's training forward must return a non-empty dict of losses, got {type(loss_dict)}"
            )
        self._check_finite(loss_dict)
        losses = sum(v.float() for v in loss_dict.values())

        self.optimizer.zero_grad(set_to_none=True)
        if self.grad_scaler is not None:
            self.grad_scaler.scale(losses).backward()
        else:
            losses.backward()
        grad_norm = None
        if self.clip_grad_norm is not None:
            if self.grad_scaler is not None:
                self.grad_scaler.unscale_(self.optimizer)
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.clip_grad_norm)

        self._write_metrics(loss_dict, data_time, grad_norm)
        if self.grad_scaler is not None:
            self.grad_scaler.step(self.optimizer)
            self.grad_scaler.update()
        else:
            self.optimizer.step()

    def _check_finite(self, loss_dict: Mapping[str, torch.Tensor]) -> None:
        bad = {k: float(v.detach()) for k, v in loss_dict.items() if not torch.isfinite(v).all()}
        if bad:
            terms = ", ".join(f"{k}={v}" for k, v in bad.items())
            raise FloatingPointError(
                f"Loss became infinite or NaN at iteration={self.iter}: {terms} "
                f"(all terms: {', '.join(f'{k}={float(v.detach()):.4g}' for k, v in loss_dict.items())})"
            )

    def _write_metrics(
        self, loss_dict: Mapping[str, torch.Tensor], data_time: float, grad_norm: Optional[torch.Tensor]
    ) -> None:
        metrics = {k: v.detach().float() for k, v in loss_dict.items()}
        if grad_norm is not None:
            metrics["grad_norm"] = grad_norm.detach().float()
        metrics = comm.reduce_dict(metrics, average=True)
        storage = get_event_storage()
        losses = {k: float(v) for k, v in metrics.items() if k != "grad_norm"}
        if len(losses) > 1:
            storage.put_scalar("total_loss", sum(losses.values()))
        storage.put_scalars(**{k: float(v) for k, v in metrics.items()})
        storage.put_scalar("data_time", data_time)

    def state_dict(self) -> Dict[str, Any]:
        state = super().state_dict()
        if self.grad_scaler is not None:
            state["grad_scaler"] = self.grad_scaler.state_dict()
        return state

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        super().load_state_dict(state_dict)
        if self.grad_scaler is not None and "grad_scaler" in state_dict:
            self.grad_scaler.load_state_dict(state_dict["grad_scaler"])
