"""Old names of the engine's arguments and attributes, kept working: an ``__init__`` declares its renamed keywords
(:func:`accepts_old_names`), and the engine reads old attributes and renames those of models saved under old names."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["OLD_OPTIMIZER_NAMES", "OLD_RATE_NAMES", "accepts_old_names", "old_names", "read_old_name"]

# What the representation optimizer was saved as before the engine gave it one name (MIB's; DB's and MuMMI's).
OLD_OPTIMIZER_NAMES = ("mib_optimizer", "auxiliary_optimizer")
# The representation's learning rate had one name per method before issue 25.
OLD_RATE_NAMES = ("mib_learning_rate", "db_learning_rate", "mummi_learning_rate")


def old_names(cls: type) -> dict[str, str]:
    """Old attribute or argument name -> its name now, for ``cls`` and its bases (:func:`accepts_old_names`)."""
    names = {old: "representation_optimizer" for old in OLD_OPTIMIZER_NAMES}
    for klass in reversed(cls.__mro__):
        names.update(getattr(klass.__dict__.get("__init__"), "_old_names", {}))
    return names


def read_old_name(model: Any, name: str) -> Any:
    """``getattr(model, <the new name of name>)``, for a ``__getattr__``; AttributeError for a name that never was."""
    new = old_names(type(model)).get(name)
    if new is None:
        raise AttributeError(f"{type(model).__name__!r} object has no attribute {name!r}")
    return getattr(model, new)


def rename_loaded_attributes(model: Any) -> None:
    """Move the attributes a model was saved with under old names (SB3's ``load`` sets them) to the new names."""
    for old, new in old_names(type(model)).items():
        if old in model.__dict__:
            model.__dict__[new] = model.__dict__.pop(old)


InitT = TypeVar("InitT", bound=Callable[..., None])


def accepts_old_names(**old_to_new: str) -> Callable[[InitT], InitT]:
    """Decorate an algorithm's ``__init__`` so that it also takes the keyword arguments' old names.

    ``@accepts_old_names(mib_learning_rate="representation_learning_rate")``: ``SAC(..., mib_learning_rate=1e-3)`` is
    ``SAC(..., representation_learning_rate=1e-3)``. The names are recorded on the class (``old_names``, with its
    bases'), where the engine finds them to read old attributes (``model.mib_learning_rate``) and the attributes of
    models saved under the old names.
    """

    def decorate(init: InitT) -> InitT:
        @functools.wraps(init)
        def wrapper(self: Any, *args: Any, **kwargs: Any) -> None:
            for old, new in old_to_new.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{old!r} is the old name of {new!r}: pass one of them, not both.")
                    kwargs[new] = kwargs.pop(old)
            init(self, *args, **kwargs)

        wrapper._old_names = dict(old_to_new)  # type: ignore[attr-defined]
        return wrapper  # type: ignore[return-value]

    return decorate
