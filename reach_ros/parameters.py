"""ROS parameters from frozen config dataclasses: declare once, read back a new config.

Each field of a (nested) config dataclass becomes one parameter named by its dotted path
(``segmentation.onset_speed_mps``), with the field's default as the parameter default.
Its description and range come from the field's :class:`reach_common.settings.Setting`
(a ``FloatingPointRange`` / ``IntegerRange`` where both bounds are given); a field without
one cannot become a parameter. Values are read once at start and turned at
once into a new frozen config, so cores never read ROS parameters; the config's own
validation reports a bad value with its name.
"""

from __future__ import annotations

import dataclasses
import textwrap
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
)

from reach_common.settings import Setting, setting_of


def _parameter_type(value: Any) -> int | None:
    if isinstance(value, bool):
        return ParameterType.PARAMETER_BOOL
    if isinstance(value, int):
        return ParameterType.PARAMETER_INTEGER
    if isinstance(value, float):
        return ParameterType.PARAMETER_DOUBLE
    if isinstance(value, str):
        return ParameterType.PARAMETER_STRING
    if isinstance(value, (tuple, list)) and value:
        if all(isinstance(v, str) for v in value):
            return ParameterType.PARAMETER_STRING_ARRAY
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return ParameterType.PARAMETER_DOUBLE_ARRAY
    return None


def _descriptor(name: str, kind: int, spec: Setting | None) -> ParameterDescriptor:
    """Return a read-only descriptor with the setting's one line and range."""
    if spec is None:
        msg = f'{name}: a ROS parameter needs a setting(...) field (description, unit, range)'
        raise TypeError(msg)
    descriptor = ParameterDescriptor(name=name, type=kind, read_only=True,
                                     description=spec.summary())
    if spec.low is None or spec.high is None:
        return descriptor
    if kind == ParameterType.PARAMETER_DOUBLE:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    elif kind == ParameterType.PARAMETER_INTEGER:
        descriptor.integer_range = [IntegerRange(
            from_value=int(spec.low), to_value=int(spec.high), step=1)]
    return descriptor


def declare_config(node: Any, config: Any, prefix: str = '') -> None:
    """Declare every field of ``config`` as a read-only parameter with its descriptor.

    Parameters
    ----------
    node : rclpy.node.Node
    config : dataclass instance
        Defaults; nested dataclasses become dotted groups. Fields whose default is None
        or an empty sequence have no ROS parameter type and keep their default.
    prefix : str
        Group of this config (``'segmentation.'``), empty at the top.
    """
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        name = f'{prefix}{field.name}'
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            declare_config(node, value, f'{name}.')
            continue
        kind = _parameter_type(value)
        if kind is None:
            continue
        descriptor = _descriptor(name, kind, setting_of(field))
        default = list(value) if isinstance(value, tuple) else value
        if kind == ParameterType.PARAMETER_DOUBLE_ARRAY:
            default = [float(v) for v in default]
        node.declare_parameter(name, default, descriptor)


def config_from_parameters(node: Any, config: Any, prefix: str = '') -> Any:
    """Return a new ``config`` built from the values of its declared parameters.

    The config's own validation runs and raises on a bad value. Fields without a
    parameter (see :func:`declare_config`) keep their value in ``config``.
    """
    changes = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        name = f'{prefix}{field.name}'
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            changes[field.name] = config_from_parameters(node, value, f'{name}.')
        elif node.has_parameter(name):
            declared = node.get_parameter(name).value
            if isinstance(value, tuple):
                declared = tuple(type(value[0])(v) for v in declared)
            elif isinstance(value, float):
                declared = float(declared)
            changes[field.name] = declared
    return dataclasses.replace(config, **changes)


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return "''" if value == '' else repr(value).replace('"', "'")
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_yaml_scalar(v) for v in value) + ']'
    return repr(value)


def parameters_yaml(node: Any, key: str) -> str:
    """Render a node's declared parameters as a documented ``--params-file`` YAML.

    Every parameter appears with its current value and its description as a comment,
    nested by its dotted groups; ``use_sim_time`` (declared by rclpy itself) is left out.
    """
    tree: dict = {}
    for name in sorted(node._parameters):
        if name == 'use_sim_time':
            continue
        parameter = node.get_parameter(name)
        descriptor = node.describe_parameter(name)
        node_dict = tree
        parts = name.split('.')
        for part in parts[:-1]:
            node_dict = node_dict.setdefault(part, {})
        node_dict[parts[-1]] = (parameter.value, descriptor.description)
    lines = [f'{key}:', '  ros__parameters:']

    def emit(subtree: dict, indent: int) -> None:
        for name, value in subtree.items():
            pad = ' ' * indent
            if isinstance(value, dict):
                lines.append(f'{pad}{name}:')
                emit(value, indent + 2)
                continue
            current, description = value
            for comment in textwrap.wrap(description, width=max(40, 95 - indent)):
                lines.append(f'{pad}# {comment}')
            current = list(current) if not isinstance(current, (str, bool, int, float)) \
                else current
            lines.append(f'{pad}{name}: {_yaml_scalar(current)}')

    emit(tree, 4)
    return '\n'.join(lines) + '\n'
