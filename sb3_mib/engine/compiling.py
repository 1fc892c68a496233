"""The compiled gradient step (``compile=True``): one ``torch.compile`` graph per step variant, CUDA graphs on a GPU.

What keeps the whole step in one graph, and why each piece is needed:

- gradients come from ``torch.autograd.grad``, which Dynamo traces into the graph only with
  ``torch._dynamo.config.trace_autograd_ops`` (``Tensor.backward`` always ends a graph);
- ``Optimizer.step`` ends a graph by design (``torch.optim.optimizer._use_grad``), so under compilation the step
  calls torch's functional Adam (:func:`torch.optim.adam.adam`) on the optimizer's own state tensors, through
  :class:`CompiledAdam`, which creates them beforehand exactly as ``Adam`` would (so save/load is unchanged);
- on CUDA the graph is replayed as a CUDA graph (``mode="reduce-overhead"``): every tensor the step mutates must
  keep its address, so the optimizer states are marked static and the learning rate is a device tensor.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import torch as th
from torch.optim.adam import adam as _adam

from sb3_mib import hardware

__all__ = ["CompiledAdam", "compile_step"]

F = TypeVar("F", bound=Callable[..., Any])


class CompiledAdam:
    """An Adam optimizer's update, for the compiled step: the state tensors and hyperparameters read once from it.

    Dynamo guards on every value of a live ``param_groups`` dict it reads, so that SB3 setting a new learning rate
    would recompile the step; this snapshot holds constants and the optimizer's own state tensors instead (created
    now if the optimizer has not stepped yet, exactly as ``Adam`` would: ``state_dict`` and save/load are unchanged).

    :param optimizer: a ``torch.optim.Adam`` with one parameter group (every optimizer sb3-mib builds)
    :param capturable: keep the step counts on the parameters' device, as CUDA graphs need
    """

    def __init__(self, optimizer: th.optim.Optimizer, capturable: bool):
        if not isinstance(optimizer, th.optim.Adam) or len(optimizer.param_groups) != 1:
            raise TypeError(
                "compile=True steps torch.optim.Adam optimizers with one parameter group (sb3-mib's defaults); got "
                f"{type(optimizer).__name__} with {len(optimizer.param_groups)} groups. Use compile=False with it."
            )
        self.optimizer = optimizer
        group = optimizer.param_groups[0]
        # The group itself is left as it is (its flags travel in the saved state_dict: a model saved from CUDA must
        # still step eagerly on a CPU); only the step counts move to the device, where Adam reads them either way.
        on_device = capturable or group["capturable"] or group["fused"]
        for param in group["params"]:
            state = optimizer.state[param]
            if not state:
                state["step"] = th.tensor(0.0, dtype=th.float32, device=param.device if on_device else "cpu")
                state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
                state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
                if group["amsgrad"]:
                    state["max_exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
            elif on_device:
                state["step"] = state["step"].to(param.device)
            # Updated in place by every replay of a CUDA graph: the parameters (SB3's log_ent_coef is no
            # nn.Parameter, which Dynamo would mark itself) and the states must keep their addresses.
            for tensor in (param, *state.values()):
                th._dynamo.mark_static_address(tensor)
        self.params: list[th.Tensor] = list(group["params"])
        states = [optimizer.state[param] for param in self.params]
        self.states: list[dict[str, th.Tensor]] = [dict(state) for state in states]
        self.lr: float = float(group["lr"])
        self.hyperparameters: dict[str, Any] = {
            "beta1": group["betas"][0],
            "beta2": group["betas"][1],
            "weight_decay": group["weight_decay"],
            "eps": group["eps"],
            "amsgrad": group["amsgrad"],
            "maximize": group["maximize"],
            "decoupled_weight_decay": group.get("decoupled_weight_decay", False),
        }

    def is_current(self) -> bool:
        """Whether the optimizer still holds these state tensors (``load_state_dict`` replaces them)."""
        return all(
            self.optimizer.state.get(param, {}).get(key) is tensor
            for param, state in zip(self.params, self.states, strict=True)
            for key, tensor in state.items()
        )

    def step(self, grads: Sequence[th.Tensor], lr: th.Tensor | float | None = None) -> None:
        """The update ``optimizer.step()`` makes with these gradients, in a form Dynamo keeps in the graph.

        :param grads: the gradients of the optimizer's parameters, in its order
        :param lr: the learning rate; a 0-d tensor when SB3's schedule changes it between calls (no recompilation);
            None: the optimizer's rate when this snapshot was taken
        """
        with th.no_grad():  # as Optimizer.step: the update is not part of any autograd graph
            _adam(
                self.params,
                list(grads),
                [state["exp_avg"] for state in self.states],
                [state["exp_avg_sq"] for state in self.states],
                [state["max_exp_avg_sq"] for state in self.states] if self.hyperparameters["amsgrad"] else [],
                [state["step"] for state in self.states],
                foreach=True,
                capturable=True,  # tensor steps and learning rate: no value leaves the graph
                differentiable=False,
                fused=False,
                grad_scale=None,
                found_inf=None,
                has_complex=False,
                lr=self.lr if lr is None else lr,
                **self.hyperparameters,
            )


def _own_code(step: F) -> F:
    """``step`` with a code object of its own. Dynamo keeps its graphs, and counts recompilations towards its limit,
    per code object: without this, every model of a process would share one method's cache and its limit of 8."""
    method = getattr(step, "__func__", step)
    function = types.FunctionType(
        method.__code__.replace(), method.__globals__, method.__name__, method.__defaults__, method.__closure__
    )
    function.__kwdefaults__ = method.__kwdefaults__
    owner = getattr(step, "__self__", None)
    return types.MethodType(function, owner) if owner is not None else function  # type: ignore[return-value]


def compile_step(step: F, device: th.device, options: dict[str, Any] | None = None) -> F:
    """``torch.compile`` a gradient step: CUDA graphs on CUDA (``"reduce-overhead"``), plain inductor elsewhere.

    The returned function traces ``torch.autograd.grad`` into its graph (see the module docstring); on CUDA each call
    starts a new CUDA-graph step, so the outputs of the previous call must have been consumed (cloned) before.

    :param step: the gradient step
    :param device: where it runs
    :param options: ``torch.compile`` arguments that replace the defaults (``mode``, ``backend``, ``fullgraph``, ...)
    """
    cuda = hardware.cuda_graphs(device)
    options = {**hardware.compile_options(device), **(options or {})}
    compiled = th.compile(_own_code(step), **options)

    # Past the recompile limit Dynamo would run the step eagerly without a word: fail instead. (Older torch versions
    # lack trace_autograd_ops: their graph breaks at each autograd.grad, and the step still gives the same numbers.)
    wanted: dict[str, Any] = {"trace_autograd_ops": True, "fail_on_recompile_limit_hit": True}
    settings = {name: value for name, value in wanted.items() if hasattr(th._dynamo.config, name)}

    def run(*args: Any, **kwargs: Any) -> Any:
        if cuda:
            th.compiler.cudagraph_mark_step_begin()
        with th._dynamo.config.patch(settings):
            return compiled(*args, **kwargs)

    return run  # type: ignore[return-value]
