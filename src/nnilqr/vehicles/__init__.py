"""Vehicles: one :class:`~nnilqr.vehicles.definition.VehicleDef` each, registered once.

The built-in vehicles are Python modules because their plants are special (``gem.py``: the
commonroad drift model with a drivetrain; ``warthog.py``: a MuJoCo skid-steer); each exposes its
definition as ``DEFINITION``. A user's vehicle is a TOML file naming a kinematics family and its
parameters (``files.py``; examples in the repository's ``vehicles/`` folder). Everything outside
this package asks :func:`get` for a vehicle and never branches on its name.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from nnilqr.vehicles.definition import VehicleDef

#: the built-in vehicles: name -> module that defines ``DEFINITION``
BUILTIN: dict[str, str] = {"gem": "nnilqr.vehicles.gem", "warthog": "nnilqr.vehicles.warthog"}

#: the repository's folder of example vehicle files (``vehicles/*.toml``)
EXAMPLES_DIR: Path = Path(__file__).resolve().parents[3] / "vehicles"

_CACHE: dict[str, VehicleDef] = {}


def names() -> tuple[str, ...]:
    """Names of the built-in vehicles."""
    return tuple(BUILTIN)


def is_file(vehicle: str | Path) -> bool:
    """True when ``vehicle`` names a vehicle file (ends in ``.toml``) rather than a name."""
    return str(vehicle).endswith(".toml")


def get(vehicle: str | Path | VehicleDef) -> VehicleDef:
    """The definition of ``vehicle``: a built-in name (``"gem"``, ``"warthog"``), a path to a
    vehicle TOML file, or a definition (returned as it is).

    Raises:
        ValueError: an unknown name (the message lists the known ones and how to give a file).
        FileNotFoundError: a vehicle file that does not exist.
    """
    from nnilqr.vehicles.definition import VehicleDef

    if isinstance(vehicle, VehicleDef):
        return vehicle
    key = str(vehicle)
    if is_file(key):
        path = Path(key).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"vehicle file not found: {path}")
        key = str(path.resolve())
        if key not in _CACHE:
            from nnilqr.vehicles.files import load_vehicle

            _CACHE[key] = load_vehicle(path)
        return _CACHE[key]
    if key not in BUILTIN:
        raise ValueError(
            f"unknown vehicle {key!r}; built-in vehicles: {', '.join(BUILTIN)}, or give a "
            "vehicle file (PATH.toml, see the README's 'Add your vehicle')"
        )
    if key not in _CACHE:
        _CACHE[key] = importlib.import_module(BUILTIN[key]).DEFINITION
    return _CACHE[key]
