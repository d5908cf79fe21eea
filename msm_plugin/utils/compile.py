"""``torch.compile`` where it works, eager mode where it does not, silently.

Compiling needs a working C/C++ compiler on CPU (Inductor writes and builds C++ kernels) and
Triton on CUDA; a machine without them must still run the model. :class:`CompiledForward`
tries ``torch.compile`` on the first call and, if compiling or the compiled call raises,
logs one line and calls the module eagerly from then on. Inference only: a failed compiled
call is simply repeated eagerly, which is safe when the call has no side effects (no
autograd graph, BatchNorm in eval mode).
"""
import logging
from typing import Optional

import torch
from torch import nn

__all__ = ["CompiledForward"]

logger = logging.getLogger(__name__)


class CompiledForward:
    """Call ``module`` through ``torch.compile(module)``, falling back to ``module`` itself.

    Not an ``nn.Module``: holding one does not register the module twice, so state-dict
    keys stay those of the eager module.

    Args:
        module: the module to call.
        name: for the log line.
        mode: ``torch.compile``'s mode (None: its default).
        dynamic: ``torch.compile``'s dynamic (False: one graph per input shape).
    """

    def __init__(self, *, module: nn.Module, name: str = "module", mode: Optional[str] = None,
                 dynamic: Optional[bool] = False):
        self.module = module
        self.name = name
        self.mode = mode
        self.dynamic = dynamic
        self._compiled = None
        self.failed: Optional[str] = None  # why compiling failed, once it has

    def __call__(self, *args, **kwargs):
        if self.failed is None:
            try:
                if self._compiled is None:
                    self._compiled = torch.compile(self.module, mode=self.mode, dynamic=self.dynamic)
                return self._compiled(*args, **kwargs)
            except Exception as e:  # no C compiler, an unsupported op, ...: eager from now on
                self.failed = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                self._compiled = None
                logger.info("torch.compile of the %s failed (%s); running it eagerly", self.name, self.failed)
        return self.module(*args, **kwargs)
