"""Methods whose arguments are spelled once: on the function or dataclass that builds what the method takes.

A plan call takes the same arguments wherever it is made: the REST clients' ``plan`` (sync and async) are called
like :func:`comat_wire.rest.plan_body`, ``PlanningService.submit``, ``plan`` and ``plan_async`` like its
``PlanCall``. :func:`called_with` gives each such method its builder's parameters, for callers, type checkers and
``help()`` alike, and hands the method what the builder makes of them.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Awaitable, Callable
from typing import Any, Concatenate, ParamSpec, TypeVar, cast

P = ParamSpec("P")
Built = TypeVar("Built")
Self_ = TypeVar("Self_")
R = TypeVar("R")


def called_with(
    build: Callable[P, Built],
) -> Callable[[Callable[[Self_, Built], R]], Callable[Concatenate[Self_, P], R]]:
    """Decorate a method ``method(self, built)`` so that it is called with ``build``'s arguments:
    ``obj.method(*args, **kwargs)`` runs ``method(obj, build(*args, **kwargs))``.

    A coroutine method stays one (its arguments are built when it is first awaited, as its own body would).
    """

    def decorate(method: Callable[[Self_, Built], R]) -> Callable[Concatenate[Self_, P], R]:
        def called(self: Self_, /, *args: P.args, **kwargs: P.kwargs) -> R:
            return method(self, build(*args, **kwargs))

        async def awaited(self: Self_, /, *args: P.args, **kwargs: P.kwargs) -> Any:
            return await cast(Awaitable[Any], method(self, build(*args, **kwargs)))

        wrapper = cast(Callable[Concatenate[Self_, P], R], awaited) if inspect.iscoroutinefunction(method) else called
        functools.update_wrapper(wrapper, method)
        del wrapper.__wrapped__  # type: ignore[attr-defined]  # help() shows the builder's parameters, not `built`
        own = inspect.signature(method)
        params = [next(iter(own.parameters.values())), *inspect.signature(build).parameters.values()]
        wrapper.__signature__ = own.replace(parameters=params)  # type: ignore[attr-defined]
        return wrapper

    return decorate
