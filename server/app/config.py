"""The application's configuration: one model, loadable from a TOML file.

Example ``robotino-slam.toml``::

    [devices]
    robot = "http://192.168.0.10"     # omit for the built-in simulated robot
    laser = "/dev/ttyACM0"            # or "rest" for the robot's /data/scan0
    northstar = "/dev/ttyUSB0"        # or "none"
    northstar_room = 3                # omit: the strongest spot pair, as the robot's daemon does
    ceiling_m = 2.8

    [server]
    api_port = 8000
    viewer_port = 8080
    token_file = "/etc/robotino-slam/token"   # mode 600; or token = "..." (less private)

    [params.ekf]
    mode = "slam"                     # the default; or "increment", "thesis", "odometry"
    r_theta = 0.04

    # [params.smoother]
    # enabled = false                 # the EKF alone (the smoother is on by default)

    [params.laser.mount]
    z = 0.42

Command-line options override the file; ``params`` is :class:`server.core.params.Params`,
validated as strictly as ``PATCH /api/params`` (numbers must be TOML numbers, ranges and
cross-field checks alike). Every section is strict too: ``api_port = "8000"`` is refused.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.app.auth import read_token_file
from server.core.params import Params


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class DevicesConfig(_Model):
    """Where the robot, the laser and the NorthStar are (``robot`` None: the simulator)."""

    robot: str | None = None
    laser: str = "rest"
    northstar: str | None = None
    #: NorthStar room 3-5 (spot pair), or None for the strongest pair (the robot daemon's rule)
    northstar_room: int | None = Field(default=None, ge=3, le=5)
    ceiling_m: float = Field(default=2.8, gt=0.5, le=10.0, allow_inf_nan=False)
    ir_unit: Literal["m", "cm", "mm"] = "m"

    @field_validator("northstar")
    @classmethod
    def _none_word(cls, v: str | None) -> str | None:
        return None if v in (None, "", "none") else v


class ServerConfig(_Model):
    """Where the REST API and the viewer listen."""

    host: str = "127.0.0.1"
    api_port: int = Field(default=8000, ge=0, le=65535)
    viewer_port: int = Field(default=8080, ge=0, le=65535)
    headless: bool = False
    token: str | None = None
    #: a file holding the token (read when ``token`` is not given), see README
    token_file: Path | None = Field(default=None, strict=False)


class SimConfig(_Model):
    """The built-in simulated robot: world, random seed and error profile."""

    world: str = "fiee_corridor"
    seed: int = Field(default=1, ge=0)
    profile: Literal["seed", "realistic"] = "seed"


class AppConfig(_Model):
    """Everything ``robotino-slam run`` needs."""

    devices: DevicesConfig = DevicesConfig()
    server: ServerConfig = ServerConfig()
    sim: SimConfig = SimConfig()
    params: Params = Params()
    recordings_dir: Path = Field(default=Path("recordings"), strict=False)


def load_config(path: Path | None, overrides: dict[str, dict[str, Any]] | None = None) -> AppConfig:
    """The config from a TOML file (or defaults) with ``overrides`` per section applied.

    Raises ValueError naming the file and the problem for unreadable or invalid files.
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text())
        except OSError as exc:
            raise ValueError(f"cannot read config file {path}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"config file {path} is not valid TOML: {exc}") from None
    for section, values in (overrides or {}).items():
        given = {k: v for k, v in values.items() if v is not None}
        if given:
            data.setdefault(section, {}).update(given)
    if "params" in data:
        data["params"] = Params().updated(data["params"])
    config = AppConfig.model_validate(data)
    server = config.server
    if server.token is None and server.token_file is not None:
        token = read_token_file(server.token_file)
        config = config.model_copy(update={"server": server.model_copy(update={"token": token})})
    return config
