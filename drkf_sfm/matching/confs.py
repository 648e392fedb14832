"""Named matcher confs (hloc's ``match_features.confs``), built on demand, never shared.

A conf is ``{"output": "matches-<name><settings>", "model": {"name": <matcher>, **settings}}``;
``output`` encodes the settings, so files made with different settings never collide. Any
registered matcher name (built-in or plug-in) is also a conf name: its defaults.
"""

from __future__ import annotations

import copy
import json
from types import MappingProxyType
from typing import Any, Mapping

from ..errors import UserError
from .matchers import available_matchers, load_matcher
from .matchers.base import BaseMatcher

DEFAULT = "mutual-nn"
AUTO = "auto"  # reconstruct's default: the matcher measured best with the features (for_features)

# Features whose best matcher through SfM is not DEFAULT (docs/results/sfm.md, "The default"):
# their descriptors are steerable, not invariant.
FOR_FEATURES: Mapping[str, str] = MappingProxyType({
    "drkf-v3": "mutual-nn-steered-subset@ratio=0.85",
    "drkf-v3-wide": "mutual-nn-steered-subset@ratio=0.85",  # drkf-v3's, widened: its descriptor space
    "aliked-n16rot": "mutual-nn-steered-subset",
})

# name -> (description, model section)
_NAMED: Mapping[str, tuple[str, Mapping[str, Any]]] = MappingProxyType({
    "mutual-nn": ("mutual nearest neighbours (the default)",
                  MappingProxyType({"name": "mutual-nn"})),
    "mutual-nn-ratio": ("mutual nearest neighbours, Lowe ratio 0.9",
                        MappingProxyType({"name": "mutual-nn", "ratio": 0.9})),
    "mutual-nn-dist": ("mutual nearest neighbours, L2 distance at most 0.7",
                       MappingProxyType({"name": "mutual-nn", "max_distance": 0.7})),
    "mutual-nn-steered": ("mutual NN at every steerer power, the power with most matches",
                          MappingProxyType({"name": "mutual-nn-steered"})),
    "mutual-nn-steered-subset": ("steerer power chosen on 1,024 keypoints, then one mutual NN",
                                 MappingProxyType({"name": "mutual-nn-steered", "mode": "subset"})),
    "mutual-nn-steered-maxsim": ("mutual NN on the elementwise max of the steered similarities",
                                 MappingProxyType({"name": "mutual-nn-steered", "mode": "max-sim"})),
})


def conf_names() -> dict[str, str]:
    """Conf name -> one-line description (named confs, then plug-in matchers' defaults)."""
    out = {name: desc for name, (desc, _) in _NAMED.items()}
    for name in available_matchers():
        out.setdefault(name, "plug-in matcher, default settings")
    return out


def for_features(features: str | Mapping[str, Any]) -> str:
    """The matcher conf ``auto`` stands for with these features (a conf name, a .pt path or a
    conf dict): the measured one of ``FOR_FEATURES``, else ``DEFAULT``."""
    name = features if isinstance(features, str) else (features.get("model") or {}).get("name")
    return FOR_FEATURES.get(str(name), DEFAULT)


def matcher_for(matcher: str | Mapping[str, Any], features: str | Mapping[str, Any]
                ) -> str | Mapping[str, Any]:
    """``matcher`` as given, or for ``AUTO`` the features' own (``for_features``)."""
    return for_features(features) if matcher == AUTO else matcher


def make_conf(name: str = DEFAULT, **settings: Any) -> dict:
    """The conf called ``name`` (``NAME@key=value`` changes its settings, see ``parse_name``),
    with ``settings`` (e.g. ``ratio=0.9``) overriding its model's and the name's."""
    name, named = parse_name(name)
    settings = {**named, **settings}
    if name in _NAMED:
        model = dict(_NAMED[name][1])
    elif name in available_matchers():
        model = {"name": name}
    else:
        raise UserError(f"unknown matcher conf {name!r}; choose from {', '.join(conf_names())}")
    model.update({k: v for k, v in settings.items() if v is not None})
    matcher = load_matcher(model)
    return {"output": output_name(matcher), "model": {"name": matcher.name, **matcher.conf}}


def parse_name(conf: str) -> tuple[str, dict[str, Any]]:
    """``NAME@key=value@...`` -> (conf name, settings), e.g. ``mutual-nn-steered-subset@ratio=0.85``:
    a named conf with some settings changed (numbers where they parse as one)."""
    name, *pairs = conf.split("@")
    settings: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UserError(f"matcher setting {pair!r} in {conf!r}: write it as key=value, e.g. ratio=0.9")
        try:
            settings[key] = float(value)
        except ValueError:
            settings[key] = value
    return name, settings


def resolve(conf: str | Mapping[str, Any] | None) -> tuple[dict, BaseMatcher]:
    """(full conf, matcher) for a conf name (``NAME@key=value`` changes its settings, see
    ``parse_name``) or dict; a dict's ``output`` is kept if given."""
    if conf is None or isinstance(conf, str):
        conf = make_conf(conf or DEFAULT)
    if not isinstance(conf, Mapping) or not isinstance(conf.get("model"), Mapping):
        raise UserError(f"a matcher conf is a name or a dict with a 'model' section, not {conf!r}")
    matcher = load_matcher(conf["model"])
    full = {"output": str(conf.get("output") or output_name(matcher)),
            "model": {"name": matcher.name, **copy.deepcopy(matcher.conf)}}
    return full, matcher


def bind_features(conf: dict, matcher: BaseMatcher, features_conf: Mapping | None
                  ) -> tuple[dict, BaseMatcher]:
    """(conf, matcher) with the settings that depend on the features (``bind_features``)
    filled in from a features file's recorded conf, so the conf is complete on any worker."""
    name = ((features_conf or {}).get("model") or {}).get("name")
    changes = matcher.bind_features(str(name) if name else None)
    if not changes:
        return conf, matcher
    model = {**conf["model"], **changes}
    return resolve({"output": conf["output"], "model": model})


def output_name(matcher: BaseMatcher) -> str:
    """``matches-<name><suffix>``, e.g. ``matches-mutual-nn-r0.9``."""
    return f"matches-{matcher.name}{matcher.output_suffix()}"


def file_conf(conf: Mapping[str, Any], matcher: BaseMatcher, features: Mapping | None) -> str:
    """The canonical JSON a matches.h5 records: matcher, settings, version, the features' conf.

    Flat (``{"output", "matcher", **settings, "features"}``) as files have recorded it since
    the first release, so those files are extended rather than refused.
    """
    out = {"output": conf["output"], "matcher": matcher.name,
           **{k: v for k, v in conf["model"].items() if k != "name"}, "features": features}
    if features and "output" in features:
        out["output"] += f"_{features['output']}"
    version = matcher.version()
    if version:
        out["version"] = version
    return json.dumps(out, sort_keys=True, separators=(",", ":"))
