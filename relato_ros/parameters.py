"""ROS parameters derived from the core's typed config (``section.field``), validated on set.

There is no list of parameters here: every field of the run-time sections of
:class:`relato_core.config.RelatoConfig` becomes one parameter named ``section.field``
(``node.odom_frame``, ``verify.min_fitness``, ``model.variant``), its default is the
dataclass default, its description is the comment next to the field in
``relato_core/config.py``. The network's architecture (stored in the checkpoint) and the
training settings (relato_lab) are offline, not parameters (``config.lifetime``). A
params file uses the same names, nested::

    registration_node:
      ros__parameters:
        node: {odom_frame: odom, base_frame: base_link}
        pipeline: {coarse: fpfh}

Values are checked by ``RelatoConfig.from_dict`` (types, ranges, cross-field rules), the same
check the CLI's YAML files get, so integers are accepted for float fields (``max_scan_age: 1``)
and anything else is rejected with the config's own message.

``python -m relato_ros.parameters`` prints the parameter table (Markdown) for the README;
``--yaml`` the params file ``config/registration_node.yaml`` (:func:`params_yaml`).
"""

from __future__ import annotations

import array
import dataclasses
import difflib
import inspect
import re
import textwrap
from dataclasses import fields
from functools import lru_cache
from typing import Any, get_type_hints

from relato_core.config import MOVED, ArchitectureConfig, RelatoConfig, flatten, lifetime
from relato_core.errors import ConfigError

__all__ = [
    'SECTIONS',
    'parameter_specs',
    'ParameterSpec',
    'declare_config_parameters',
    'config_from_flat',
    'apply_changes',
    'changed_sections',
    'parameter_table',
    'params_yaml',
    'run_time_refusal',
    'unknown_overrides',
    'unknown_reason',
]

SECTIONS: tuple[str, ...] = tuple(f.name for f in fields(RelatoConfig))

_FIELD_LINE = re.compile(r'^    (\w+)\s*:\s*[^=]+=.*?(?:#\s*(.*))?$')
_COMMENT_LINE = re.compile(r'^    #\s*(.*)$')


class ParameterSpec:
    """One ROS parameter: name, default, the type's name and a description.

    Attributes:
        name: ``section.field``.
        default: the config default (plain Python value).
        type_name: ``bool``, ``int``, ``float``, ``str``, ``list[float]``, ...
        description: from the comment next to the field in ``relato_core/config.py``.
    """

    __slots__ = ('name', 'default', 'type_name', 'description')

    def __init__(self, name: str, default: Any, type_name: str, description: str) -> None:
        self.name = name
        self.default = default
        self.type_name = type_name
        self.description = description

    def __repr__(self) -> str:
        return f'ParameterSpec({self.name!r}, {self.default!r}, {self.type_name!r})'


def _field_comments(cls: type) -> dict[str, str]:
    """``field -> comment`` read from the dataclass source (trailing or preceding comments)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    comments: dict[str, str] = {}
    pending: list[str] = []
    for line in source.splitlines():
        comment = _COMMENT_LINE.match(line)
        if comment:
            pending.append(comment.group(1).strip())
            continue
        match = _FIELD_LINE.match(line)
        if match:
            parts = pending + ([match.group(2).strip()] if match.group(2) else [])
            comments[match.group(1)] = '; '.join(p for p in parts if p)
        pending = []
    return comments


def _type_name(hint: Any) -> str:
    return getattr(hint, '__name__', None) if not getattr(hint, '__args__', None) else str(hint)


@lru_cache(maxsize=1)
def parameter_specs() -> tuple[ParameterSpec, ...]:
    """Every parameter the node declares, in config order."""
    defaults = flatten(RelatoConfig())
    specs = []
    section_types = get_type_hints(RelatoConfig)
    for section in SECTIONS:
        if lifetime(section) != 'runtime':
            continue  # the architecture (checkpoint): offline only
        cls = section_types[section]
        hints = get_type_hints(cls)
        # a section may be made of classes of its own (TrackingConfig): their comments too
        comments = {k: v for c in reversed(cls.__mro__) for k, v in _field_comments(c).items()}
        for f in fields(cls):
            name = f'{section}.{f.name}'
            type_name = _type_name(hints[f.name]).replace('typing.', '')
            specs.append(ParameterSpec(name, defaults[name], type_name, comments.get(f.name, '')))
    return tuple(specs)


def _plain(value: Any) -> Any:
    """A parameter value as plain Python (rclpy gives ``array.array`` for numeric arrays)."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    if hasattr(value, 'tolist'):  # numpy arrays
        return value.tolist()
    return value


def config_from_flat(values: dict[str, Any]) -> RelatoConfig:
    """Builds a validated config from ``{'section.field': value}`` (unknown names are errors).

    Raises:
        ConfigError: an unknown name, a wrong type or a value out of range.
    """
    nested: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        section, dot, key = name.partition('.')
        if not dot or section not in SECTIONS:
            raise ConfigError(f'unknown parameter {name!r}')
        nested.setdefault(section, {})[key] = _plain(value)
    return RelatoConfig.from_dict(nested)


def apply_changes(current: RelatoConfig, changes: dict[str, Any]) -> RelatoConfig:
    """The config with some parameters changed, validated as a whole.

    Args:
        current: the config in force.
        changes: ``{'section.field': new value}``; names outside the config's sections (e.g.
            ``use_sim_time``) are ignored.

    Raises:
        ConfigError: the changed config is invalid (the message says why).
    """
    values = flatten(current, offline=True)
    runtime = flatten(current)
    for name, value in changes.items():
        section, _, key = name.partition('.')
        if section not in SECTIONS:
            continue
        if name not in runtime:
            _not_a_parameter(name, section, key, name in values)
        if value is None:
            raise ConfigError(f'parameter {name!r} cannot be unset')
        values[name] = value
    return config_from_flat(values)


def _not_a_parameter(name: str, section: str, key: str, offline: bool) -> None:
    """Raises why ``name`` is no node parameter (:func:`unknown_reason`).

    Raises:
        ConfigError: always.
    """
    if offline:
        weights = 'architecture setting: it comes with the weights'
        raise ConfigError(f'{name} is not a node parameter ({weights})')
    raise ConfigError(unknown_reason(name))


def unknown_reason(name: str, known: tuple[str, ...] | None = None) -> str:
    """Why ``name`` is no parameter, in one line, with the closest valid name: ``unknown
    parameter 'deskew.enable'; did you mean 'deskew.enabled'?``. Also a name a section held
    before (``now verify.min_fitness``), an architecture field (it comes with the weights) or a
    training setting.

    Args:
        name: the name asked for.
        known: every name the node has (default: the config's; the node adds rclpy's own,
            e.g. ``use_sim_time``).
    """
    known = tuple(known) if known is not None else tuple(s.name for s in parameter_specs())
    section, _, key = name.partition('.')
    weights = 'architecture setting: it comes with the weights'
    if name in MOVED:
        return f'unknown parameter {name!r} (now {MOVED[name]})'
    if section == 'architecture' or (
        section == 'model' and key in {f.name for f in fields(ArchitectureConfig)}
    ):
        return f'{name} is not a node parameter ({weights}: architecture.{key})'
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.8)
    if close:
        return f'unknown parameter {name!r}; did you mean {close[0]!r}?'
    leaf = name.rpartition('.')[2]
    same = [k for k in known if k.rpartition('.')[2] == leaf]
    if same:
        return f'unknown parameter {name!r}; did you mean {" or ".join(map(repr, same))}?'
    if section == 'model':
        training = "training settings are relato train's, not node parameters"
        return f'unknown parameter {name!r} ({training})'
    return (
        f'unknown parameter {name!r} (every parameter: ros2 param list, or python -m '
        'relato_ros.parameters)'
    )


def unknown_overrides(overrides: Any, known: Any) -> str | None:
    """One line naming each override that is no parameter (``None``: every one is).

    Args:
        overrides: the names given (``-p``, ``--params-file``, ``parameter_overrides``).
        known: the names the node declared.
    """
    known = tuple(known)
    bad = [name for name in overrides if name not in known]
    if not bad:
        return None
    return '; '.join(unknown_reason(name, known) for name in sorted(bad))


def run_time_refusal(old: RelatoConfig, new: RelatoConfig) -> str | None:
    """Why the change ``old -> new`` cannot take effect while the node runs (``None``: it can).

    The process-wide settings that the pipeline applies when it is built can be set again but
    not undone: glibc's heap setting stays once made (``pipeline.keep_heap``), and a BLAS or
    torch thread cap stays until another cap replaces it (``0``, "the library's own", is no cap).
    """
    reasons = []
    if old.pipeline.keep_heap and not new.pipeline.keep_heap:
        reasons.append('pipeline.keep_heap: the heap setting is process-wide and stays once made')
    if new.pipeline.blas_threads == 0 and old.pipeline.blas_threads != 0:
        reasons.append("pipeline.blas_threads: 0 (BLAS's own) cannot lift a cap already set")
    if new.model.threads == 0 and old.model.threads != 0:
        reasons.append("model.threads: 0 (torch's own) cannot lift a cap already set")
    if new.map != old.map:
        names = sorted(k for k, v in dataclasses.asdict(new.map).items()
                       if getattr(old.map, k) != v)  # fmt: skip
        reasons.append(f'map.{", map.".join(names)}: the map is loaded and set up at start')
    if not reasons:
        return None
    return 'cannot change at run time (restart the node with it): ' + '; '.join(reasons)


def changed_sections(old: RelatoConfig, new: RelatoConfig) -> set[str]:
    """Names of the sections whose values differ."""
    a, b = old.to_dict(), new.to_dict()
    return {s for s in SECTIONS if a[s] != b[s]}


def declare_config_parameters(node: Any) -> RelatoConfig:
    """Declares every config field on ``node`` and reads the values back as a config.

    Overrides from ``--ros-args --params-file`` / ``-p`` take precedence over the defaults.
    Parameters are dynamically typed in ROS and type-checked by the config, so an integer in
    a YAML file is accepted for a float field.

    Args:
        node: an ``rclpy.node.Node``.

    Returns:
        The validated config.

    Raises:
        ConfigError: an override is invalid (wrong type, out of range, inconsistent).
    """
    from rcl_interfaces.msg import ParameterDescriptor

    declared = []
    for spec in parameter_specs():
        text = f'({spec.type_name}) {spec.description}'.strip()
        descriptor = ParameterDescriptor(
            name=spec.name,
            description=text,
            additional_constraints=f'type {spec.type_name}; validated by relato_core.config',
            dynamic_typing=True,
        )
        declared.append((spec.name, spec.default, descriptor))
    params = node.declare_parameters('', declared)
    return config_from_flat({p.name: p.value for p in params})


def _markdown_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return f"'{value}'"
    return str(value)


def parameter_table() -> str:
    """The Markdown table of every parameter (name, type, default, description)."""
    lines = ['| parameter | type | default | description |', '|---|---|---|---|']
    for spec in parameter_specs():
        description = spec.description.replace('|', '\\|')
        lines.append(
            f'| `{spec.name}` | {spec.type_name} | `{_markdown_value(spec.default)}` | '
            f'{description} |'
        )
    return '\n'.join(lines)


# the sections a robot sets (frames, mounting, QoS, failure policy, motion compensation)
ROBOT_SECTIONS: tuple[str, ...] = ('node', 'deskew')
_YAML_HEADER = """\
# Parameters of registration_node (`--ros-args --params-file config/registration_node.yaml`).
# Generated from relato_core/config.py (`python -m relato_ros.parameters --yaml`; a test checks
# that it is): the values are the defaults, the comments the config's. Change here what your
# robot needs; every other parameter, with its default: `python -m relato_ros.parameters`.
# A name that is not a parameter stops the node with the closest valid one.
"""


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, list):
        return '[' + ', '.join(_yaml_value(v) for v in value) + ']'
    if isinstance(value, str):
        return value if re.fullmatch(r'[A-Za-z_][\w/]*', value) else repr(value)
    return repr(value)


def params_yaml(sections: tuple[str, ...] = ROBOT_SECTIONS) -> str:
    """The params file of ``sections`` (``config/registration_node.yaml``): each parameter with
    its default and the config's comment above it."""
    lines = [_YAML_HEADER.rstrip('\n'), 'registration_node:', '  ros__parameters:']
    for section in sections:
        lines.append(f'    {section}:')
        for spec in parameter_specs():
            if spec.name.partition('.')[0] != section:
                continue
            lines += textwrap.wrap(spec.description, 99, initial_indent='      # ',
                                   subsequent_indent='      # ')  # fmt: skip
            lines.append(f'      {spec.name.partition(".")[2]}: {_yaml_value(spec.default)}')
    return '\n'.join(lines) + '\n'


if __name__ == '__main__':
    import sys

    print(params_yaml() if sys.argv[1:] == ['--yaml'] else parameter_table(), end='')
