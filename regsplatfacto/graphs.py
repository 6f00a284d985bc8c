"""CUDA graphs for fixed-shape pieces of the training step: one replay instead of hundreds of launches.

The geometric losses are some 1,100 small ops and 400 kernel launches per step (forward and
backward); on a GPU the step is host-bound (docs/results.md, "Training cost"), so launching
them cost more than running them. Their inputs have fixed shapes at each resolution of the schedule
and they never wait for the GPU (losses.py is written sync-free for this), so `GraphCache` captures
their forward and backward once per input signature with `torch.cuda.make_graphed_callables` and
replays them afterwards. On a CPU, or with `enabled=False`, it calls the function.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import torch
from rich.console import Console
from torch import Tensor

CONSOLE = Console()


class GraphCache:
    """Calls `fn(*args)` (tensors in, a tuple of tensors out) through CUDA graphs captured per
    `(key, shapes, dtypes, requires_grad)`; `key` names what `fn` computes beyond its arguments (its
    closure), so two calls with one key must compute the same function of their arguments.

    Randomness inside `fn` (torch.rand on the default CUDA generator) draws fresh numbers at each
    replay. The outputs are views of static buffers: read them before the next call of that
    signature. Gradients flow to every argument that requires grad, as in the eager call."""

    def __init__(self, enabled: bool = True, warmup: int = 3):
        self.enabled, self.warmup = enabled, warmup
        self._graphs: dict[Hashable, Callable] = {}
        self.failed: list[str] = []
        """Why each signature that could not be captured runs eagerly."""

    def __len__(self) -> int:
        """The number of captured graphs."""
        return len(self._graphs) - len(self.failed)

    def __call__(self, key: Hashable, fn: Callable[..., tuple[Tensor, ...]], *args: Tensor) -> tuple[Tensor, ...]:
        if not (self.enabled and args and args[0].is_cuda):
            return fn(*args)
        signature = (key,) + tuple((tuple(a.shape), a.dtype, a.requires_grad) for a in args)
        graphed = self._graphs.get(signature)
        if graphed is None:
            # Fresh leaves as the static inputs: the capture's warm-up runs never touch the caller's graph.
            static = tuple(a.detach().clone().requires_grad_(a.requires_grad) for a in args)
            try:
                graphed = torch.cuda.make_graphed_callables(
                    fn, static, num_warmup_iters=self.warmup, allow_unused_input=True
                )
            except RuntimeError as err:  # an op that cannot be captured: say so, and run this one eagerly
                CONSOLE.print(
                    f"[yellow]regsplatfacto: CUDA graph capture failed for {key} ({err}); "
                    "these calls run eagerly (slower, same numbers)[/yellow]"
                )
                graphed = fn
                self.failed.append(f"{key}: {err}")
            self._graphs[signature] = graphed
        return graphed(*args)
