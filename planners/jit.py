"""The planning core's compiler: numba's ``njit`` (cached on disk, without the GIL) where numba
can run, the plain Python functions where it cannot (not installed, or a process that may not
map executable memory, as under systemd's ``MemoryDenyWriteExecute``).

Modules with compiled loops check :data:`COMPILED` and, where it is False, compute the same
numbers with numpy and scipy instead of running their kernels as slow Python.
"""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType
from typing import Any, Literal, TypeVar

_Fn = TypeVar("_Fn", bound=Callable[..., Any])

__all__ = ["COMPILED", "jit"]


def _load_numba() -> ModuleType | None:
    try:
        import numba
    except (ImportError, OSError):  # no JIT here (MemoryDenyWriteExecute refuses executable memory)
        return None
    return numba


_numba = _load_numba()

#: Whether kernels are compiled.
COMPILED = _numba is not None


def jit(inline: Literal["never", "always"] = "never") -> Callable[[_Fn], _Fn]:
    """``numba.njit(cache=True, nogil=True)``; the function itself where numba is unavailable.

    The cache lives beside the source, else in ``NUMBA_CACHE_DIR`` or the user's cache folder;
    where none is writable, kernels compile in every process instead."""
    numba = _numba
    if numba is None:
        return lambda f: f

    def compile_(fn: _Fn) -> _Fn:
        try:
            out: _Fn = numba.njit(cache=True, nogil=True, inline=inline)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            out = numba.njit(nogil=True, inline=inline)(fn)
        return out

    return compile_
