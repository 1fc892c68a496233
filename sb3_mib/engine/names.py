"""Old names of the engine's arguments and attributes, kept working: an ``__init__`` declares its renamed keywords
(:func:`accepts_old_names`), each old name is a property of the class that reads and writes the new one
(:func:`add_old_name_properties`), and a model saved or loaded under old names gets the new ones
(:func:`rename_loaded_attributes`, :func:`load_kwargs`)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = [
    "OLD_OPTIMIZER_NAMES",
    "OLD_RATE_NAMES",
    "accepts_old_names",
    "add_old_name_properties",
    "load_kwargs",
    "old_names",
    "rename_loaded_attributes",
    "with_representation_optimizer",
]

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


def _forwarding_property(new: str) -> property:
    def get(self: Any) -> Any:
        return getattr(self, new)

    def set_(self: Any, value: Any) -> None:
        setattr(self, new, value)

    return property(get, set_, doc=f"The old name of ``{new}``.")


def add_old_name_properties(cls: type) -> None:
    """Make every old name of ``cls`` a property that reads and writes its new name (``db.kl_weight = 0.5`` sets
    ``kl_coef``), where the class and its bases define nothing of that name."""
    for old, new in old_names(cls).items():
        if not any(old in klass.__dict__ for klass in cls.__mro__):
            setattr(cls, old, _forwarding_property(new))


def load_kwargs(cls: type, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``load``'s keyword arguments with each new name also given under its old names, so that it wins over the value
    a file saved under an old name holds (SB3's ``load`` sets the file's attributes, then the keywords)."""
    kwargs = dict(kwargs)
    for old, new in old_names(cls).items():
        if old in kwargs and new != "representation_optimizer":
            kwargs.setdefault(new, kwargs[old])
        if new in kwargs and new != "representation_optimizer":
            kwargs[old] = kwargs[new]
    return kwargs


def with_representation_optimizer(params: dict[str, Any], optimizer: Any) -> dict[str, Any]:
    """A file's saved states, its representation optimizer's under today's name: dropped when the model has none (Non-Loss
    saved an Adam that never stepped; a loss switched off after construction saved the one it had), and the fresh
    optimizer's own where the file has none (a loss switched on by ``load``)."""
    params = dict(params)
    for old_name in OLD_OPTIMIZER_NAMES:
        if old_name in params:
            params["representation_optimizer"] = params.pop(old_name)
    if optimizer is None:
        params.pop("representation_optimizer", None)
    elif "representation_optimizer" not in params:
        params["representation_optimizer"] = optimizer.state_dict()
    return params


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
