"""``host_call``: :func:`jax.pure_callback` for the NumPy and Numba kernels, without its cost per
operand.

``jax.pure_callback`` (jax 0.10.2, pinned) hands its callback ``jax.Array`` copies of the operands,
made with ``device_put`` one operand at a time: about 17 µs each on a 2-core EPYC. The kernel's step
takes 19 operands (the state, the action and the body's 15 tables), so a robot stepped alone, as
evaluation steps it, spent about 0.75 ms of its 1 ms step there against 0.16 ms in the kernel.
``host_call`` binds a primitive of its own, lowered to the same XLA host-callback target as
``pure_callback``, whose callback receives XLA's buffers as NumPy arrays directly. Its batching rule
is ``pure_callback``'s, with ``vmap_method="broadcast_all"`` or ``"expand_dims"``.

The callback must be pure: XLA may call it any number of times, or not at all if its results are
unused. Like ``pure_callback`` it runs on any backend: on a GPU, XLA copies the operands to the host
and the results back, which is the orientation observation's round trip there.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax._src.callback import emit_python_callback
from jax._src.ffi import ffi_batching_rule
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir

VMAP_METHODS = ("broadcast_all", "expand_dims")

_host_call_p = Primitive("morphcomp_host_call")
_host_call_p.multiple_results = True


def host_call(
    callback: Callable[..., Sequence[np.ndarray]],
    result_shapes: Sequence[jax.ShapeDtypeStruct],
    *args: jax.Array,
    vmap_method: str,
) -> list[jax.Array]:
    """``callback(*args)`` on the host, on NumPy arrays, returning a tuple of NumPy arrays, one per
    ``result_shapes``.

    The same contract as ``jax.pure_callback(callback, result_shapes, *args, vmap_method=...)``,
    with flat operands and results; ``vmap_method`` is ``"broadcast_all"`` or ``"expand_dims"``.
    """
    if vmap_method not in VMAP_METHODS:
        raise ValueError(f"host_call supports vmap_method {' or '.join(VMAP_METHODS)}, not {vmap_method!r}")
    result_avals = tuple(jax.core.ShapedArray(s.shape, s.dtype) for s in result_shapes)
    return _host_call_p.bind(*args, callback=callback, result_avals=result_avals, vmap_method=vmap_method)


def _abstract_eval(*avals: Any, callback: Callable, result_avals: tuple, vmap_method: str) -> tuple:
    return result_avals


def _results(callback: Callable, arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """``callback(*arrays)`` as a tuple, eagerly and under jit alike."""
    results = callback(*arrays)
    if not isinstance(results, tuple | list):  # a lone array would be unpacked row by row
        raise TypeError(f"host_call's callback returned {type(results).__name__}, not a tuple of arrays")
    return tuple(results)


def _impl(*args: Any, callback: Callable, result_avals: tuple, vmap_method: str) -> list[jax.Array]:
    return [jax.numpy.asarray(x) for x in _results(callback, [np.asarray(a) for a in args])]


def _lowering(ctx: Any, *args: Any, callback: Callable, result_avals: tuple, vmap_method: str) -> Any:
    results, _, _ = emit_python_callback(
        ctx,
        lambda *arrays: _results(callback, arrays),
        None,
        list(args),
        ctx.avals_in,
        ctx.avals_out,
        has_side_effect=False,
        returns_token=False,
    )
    return results


_host_call_p.def_abstract_eval(_abstract_eval)
_host_call_p.def_impl(_impl)
mlir.register_lowering(_host_call_p, _lowering, cacheable=False)
batching.primitive_batchers[_host_call_p] = functools.partial(ffi_batching_rule, _host_call_p)
