"""Matcher plug-ins: one module per matcher, each a ``BaseMatcher`` subclass.

Built-in matchers are listed in ``BUILTIN`` (name -> ``module:Class``); third-party ones are
found through the entry-point group ``drkf_sfm.matchers``, so ``pip install`` of a package
that declares, in its pyproject.toml::

    [project.entry-points."drkf_sfm.matchers"]
    my-matcher = "my_package.matcher:MyMatcher"

makes ``drkf-sfm match --matcher my-matcher`` work. Lookups read the installed entry points
each time: there is no module-level registry to mutate.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import logging
from types import MappingProxyType
from typing import Any, Mapping

from ...errors import UserError
from .base import BaseMatcher

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "drkf_sfm.matchers"
BUILTIN: Mapping[str, str] = MappingProxyType({
    "mutual-nn": "drkf_sfm.matching.matchers.mutual_nn:MutualNN",
    "mutual-nn-steered": "drkf_sfm.matching.matchers.steered:SteeredMutualNN",
})

__all__ = ["BaseMatcher", "ENTRY_POINT_GROUP", "BUILTIN", "available_matchers",
           "matcher_class", "load_matcher"]


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    found = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in BUILTIN:
            logger.warning("warning: ignoring plug-in matcher %r (%s): a built-in has that name",
                           ep.name, ep.value)
        else:
            found.setdefault(ep.name, ep)
    return found


def available_matchers() -> list[str]:
    """Built-in names first, then installed plug-ins, each sorted."""
    return sorted(BUILTIN) + sorted(_entry_points())


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


def matcher_class(name: str) -> type[BaseMatcher]:
    """The class registered as ``name``; ``UserError`` if unknown or not a ``BaseMatcher``."""
    if name in BUILTIN:
        cls, where = _load(BUILTIN[name]), BUILTIN[name]
    else:
        eps = _entry_points()
        if name not in eps:
            raise UserError(f"unknown matcher {name!r}; available: "
                            f"{', '.join(available_matchers())}")
        where = eps[name].value
        try:
            cls = eps[name].load()
        except Exception as e:  # a broken plug-in must not look like our bug
            raise UserError(f"matcher plug-in {name!r} ({where}) failed to load: {e}") from None
    if not (isinstance(cls, type) and issubclass(cls, BaseMatcher)):
        raise UserError(f"matcher {name!r} ({where}) is not a drkf_sfm BaseMatcher subclass")
    return cls


def load_matcher(model: Mapping[str, Any]) -> BaseMatcher:
    """An instance from a conf's ``model`` section: ``{"name": ..., **settings}``."""
    if "name" not in model:
        raise UserError("a matcher conf's model needs a 'name'")
    name = str(model["name"])
    return matcher_class(name)({k: v for k, v in model.items() if k != "name"}, name=name)
