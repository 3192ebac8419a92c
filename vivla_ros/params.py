"""One way to declare a node's parameters: a typed table that declares them (with descriptors and ranges),
validates values, generates the node's CLI flags and writes its ``config/<node>.yaml`` params file.

    SIM_PARAMS = ParamTable("vivla_sim", [
        Param("seed", 0, "layout seed; applied by /sim/reset"),
        Param("camera_rate", 30.0, "Hz of sim time for the camera images; 0 disables them", lo=0.0, hi=200.0),
    ])
    values = SIM_PARAMS.declare(node)           # in the node's __init__: {name: value}, validated
    SIM_PARAMS.add_arguments(parser)            # --seed, --camera-rate, ... (only the ones given become overrides)
    SIM_PARAMS.overrides(args)                  # -> [rclpy.parameter.Parameter]
    SIM_PARAMS.params_yaml()                    # what `--ros-args --params-file config/vivla_sim.yaml` reads

A leaf module (imports nothing of ours). The params file is plain ROS 2: rcl parses it, no launch needed.
"""

from __future__ import annotations

import argparse
import array
import json
import math
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

_TYPES = (bool, int, float, str, tuple)


@dataclass(frozen=True)
class Param:
    """One ROS parameter: its name, default (whose type is the parameter's type) and what it means."""

    #: parameter name, as ROS sees it (``-p name:=value``); the CLI flag is ``--name-with-dashes``
    name: str
    #: default value; its type (bool, int, float, str, or a tuple of floats: a double array) is the parameter's
    #: type
    default: Any
    #: one line: what the parameter does, with its unit
    description: str
    #: inclusive lower bound of a number (None: none)
    lo: float | None = None
    #: inclusive upper bound of a number (None: none)
    hi: float | None = None
    #: values a string may take (None: any)
    choices: tuple[str, ...] | None = None
    #: read at start only: a set at run time is refused
    read_only: bool = False
    #: offered as a CLI flag of ``vivla node <kind>`` (the rest: ``--ros-args -p name:=value``)
    cli: bool = True

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"Param name must be an identifier, got {self.name!r}")
        if type(self.default) not in _TYPES or (
            isinstance(self.default, tuple) and not all(type(x) is float for x in self.default)
        ):
            raise ValueError(
                f"Param {self.name}: default must be a bool, int, float, str or a tuple of floats, got {self.default!r}"
            )
        numeric = type(self.default) in (int, float)
        if (self.lo is not None or self.hi is not None) and not numeric:
            raise ValueError(f"Param {self.name}: a range needs a number default, got {self.default!r}")
        if self.lo is not None and self.hi is not None and not self.lo <= self.hi:
            raise ValueError(f"Param {self.name}: lo must be <= hi, got {self.lo!r} > {self.hi!r}")
        if self.choices is not None and not isinstance(self.default, str):
            raise ValueError(f"Param {self.name}: choices need a str default, got {self.default!r}")
        problem = self.check(self.default)
        if problem:
            raise ValueError(f"Param {self.name}: default {problem}")

    @property
    def type(self) -> type:
        return type(self.default)

    def check(self, value: Any) -> str | None:
        """Why ``value`` is not a valid value of this parameter (None: it is)."""
        t = self.type
        if t is float and type(value) is int:
            value = float(value)
        if t is tuple:
            if (
                not isinstance(value, (list, tuple, array.array))
                or len(value) != len(self.default)
                or not all(type(x) in (int, float) and math.isfinite(x) for x in value)
            ):
                return f"{self.name}={value!r} is not {len(self.default)} finite numbers"
            return None
        if type(value) is not t:
            return f"{self.name}={value!r} is not a {t.__name__}"
        if t in (int, float):
            if not math.isfinite(value):
                return f"{self.name}={value!r} is not finite"
            if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
                return f"{self.name}={value!r} is outside [{self.lo}, {self.hi}]"
        if self.choices is not None and value not in self.choices:
            return f"{self.name}={value!r} is not one of {list(self.choices)}"
        return None

    def descriptor(self):
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

        ptype = {
            bool: ParameterType.PARAMETER_BOOL,
            int: ParameterType.PARAMETER_INTEGER,
            float: ParameterType.PARAMETER_DOUBLE,
            str: ParameterType.PARAMETER_STRING,
            tuple: ParameterType.PARAMETER_DOUBLE_ARRAY,
        }[self.type]
        d = ParameterDescriptor(name=self.name, type=ptype, description=self.description, read_only=self.read_only)
        if self.lo is not None or self.hi is not None:
            lo = -1e300 if self.lo is None else self.lo
            hi = 1e300 if self.hi is None else self.hi
            if self.type is int:
                d.integer_range = [IntegerRange(from_value=int(max(lo, -(2**62))), to_value=int(min(hi, 2**62)))]
            else:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi))]
        if self.choices is not None:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        return d

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


class ParamTable:
    """The parameters of one node (see the module docstring)."""

    def __init__(self, node_name: str, params: Sequence[Param]):
        self.node_name = node_name
        self._params = {p.name: p for p in params}
        if len(self._params) != len(params):
            raise ValueError(f"ParamTable {node_name}: duplicate parameter names")

    def __iter__(self) -> Iterator[Param]:
        return iter(self._params.values())

    def __getitem__(self, name: str) -> Param:
        return self._params[name]

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def check(self, name: str, value: Any) -> str | None:
        """Why ``name=value`` is refused (None: accepted), for an on-set-parameters callback."""
        p = self._params.get(name)
        if p is None:
            return f"{name!r} is not a parameter of {self.node_name}"
        if p.read_only:
            return f"{name} is read at start only"
        return p.check(value)

    def declare(self, node) -> dict[str, Any]:
        """Declare every parameter on ``node`` (with its descriptor) and return the values it got, validated:
        a bad value (a params file, ``-p``) raises ValueError naming it."""
        from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

        values = {}
        overrides = getattr(node, "_parameter_overrides", {})  # rclpy's: from -p, a params file, the constructor
        for p in self:
            given = overrides.get(p.name)
            problem = p.check(given.value) if given is not None else None
            if problem:  # the same refusal rclpy's range check would raise, in our words
                raise ValueError(f"{self.node_name}: parameter {problem}")
            try:
                node.declare_parameter(p.name, list(p.default) if p.type is tuple else p.default, p.descriptor())
            except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
                raise ValueError(f"{self.node_name}: parameter {p.name}: {exc}") from exc
            v = node.get_parameter(p.name).value
            problem = p.check(v)
            if problem:
                raise ValueError(f"{self.node_name}: parameter {problem}")
            values[p.name] = float(v) if p.type is float else tuple(float(x) for x in v) if p.type is tuple else v
        return values

    # ------------------------------------------------------------------ CLI and params file
    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """A flag per CLI parameter (none given: the node's default, or its params file, applies)."""
        for p in self:
            if not p.cli:
                continue
            help_ = f"{p.description} (default {p.default!r})"
            if p.type is bool:
                parser.add_argument(
                    p.flag, dest=p.name, action=argparse.BooleanOptionalAction, default=None, help=help_
                )
            elif p.type is tuple:
                parser.add_argument(p.flag, dest=p.name, type=float, nargs=len(p.default), default=None, help=help_)
            else:
                parser.add_argument(
                    p.flag,
                    dest=p.name,
                    type=p.type,
                    default=None,
                    help=help_,
                    choices=list(p.choices) if p.choices else None,
                )

    def overrides(self, args: argparse.Namespace) -> list:
        """The flags given on the command line, as rclpy Parameters (checked: a bad one raises ValueError)."""
        from rclpy.parameter import Parameter

        out = []
        for p in self:
            value = getattr(args, p.name, None) if p.cli else None
            if value is None:
                continue
            problem = p.check(value)
            if problem:
                raise ValueError(f"{self.node_name}: {problem}")
            out.append(Parameter(p.name, value=[float(x) for x in value] if p.type is tuple else value))
        return out

    def params_yaml(self) -> str:
        """The node's params file with every default, one comment line per parameter (YAML)."""
        lines = [
            f"# {self.node_name}: its parameters and defaults (generated from the node's ParamTable; use with",
            f"#   vivla node ... --ros-args --params-file config/{self.node_name}.yaml)",
            f"{self.node_name}:",
            "  ros__parameters:",
        ]
        for p in self:
            rng = f" [{p.lo}, {p.hi}]" if p.lo is not None or p.hi is not None else ""
            rng += f" (one of {', '.join(p.choices)})" if p.choices else ""
            lines.append(f"    # {p.description}{rng}" + (" (read at start only)" if p.read_only else ""))
            lines.append(f"    {p.name}: {json.dumps(list(p.default) if p.type is tuple else p.default)}")
        return "\n".join(lines) + "\n"
