"""Settings of the Zenoh node (``VANP_ZENOH_*``), next to the service's own ``Settings`` (``VANP_*``).

The model, execution providers, threads and input limits come from :class:`service.settings.Settings`
so HTTP and Zenoh refuse and answer the same way; this class adds what only the node needs: the
Zenoh session (mode, endpoints, configuration file), the key prefix and robot ids, the watchdog,
queues, and the ROS 2 mapping. List and mapping fields accept JSON or comma-separated text in the
environment, e.g. ``VANP_ZENOH_CONNECT=tcp/router:7447`` or ``VANP_ZENOH_ROS2=robot1=/robot1,robot2=/robot2``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.rmw_zenoh import check_node_name
from service.ros2_keys import (
    CAMERA_TOPIC,
    CMD_VEL_TOPIC,
    GOAL_TOPIC,
    PATH_TOPIC,
    parse_mapping,
    parse_namespace,
)

#: Robot ids are one key chunk: no '/', no wildcards, no leading '_' (reserved for the node's own keys).
ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


def check_robot_id(robot: str) -> str:
    """A valid robot id, or ValueError saying what is allowed."""
    if not ROBOT_ID_RE.match(robot):
        raise ValueError(
            f"robot id {robot!r} must be 1-64 characters of letters, digits, '_', '.', '-' and start with a letter or digit"
        )
    return robot


def _split_list(value: Any) -> Any:
    """Comma-separated text or a JSON list -> list of stripped strings."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


class ZenohSettings(BaseSettings):
    """Everything the Zenoh node is configured by besides the model (see :class:`service.settings.Settings`)."""

    model_config = SettingsConfigDict(env_prefix="VANP_ZENOH_", extra="ignore")

    # --- the Zenoh session (zenoh-python's usual flags) ---------------------------------------
    # peer | client | router; None keeps the configuration file's (or Zenoh's default, peer).
    mode: str | None = None
    connect: Annotated[list[str], NoDecode] = Field(default_factory=list)  # endpoints, e.g. tcp/router:7447
    listen: Annotated[list[str], NoDecode] = Field(default_factory=list)  # endpoints, e.g. tcp/0.0.0.0:7448
    config: Path | None = None  # a Zenoh configuration file (JSON5/YAML); flags above override it
    multicast_scouting: bool | None = None  # None keeps the file's / Zenoh's default (on)
    cfg: Annotated[list[str], NoDecode] = Field(default_factory=list)  # extra 'KEY:JSON5' config entries
    # Where the running node writes its id (JSON, atomically); `vanp-zenoh --check` with the same setting then
    # asks exactly that node, so a container's health check is about its own node, not any node of the fleet.
    status_file: Path | None = None
    # Seconds to keep retrying when the session cannot open (a client whose router is not up yet); 0 = once.
    open_retry_s: float = Field(default=60.0, ge=0.0)

    # --- TLS and access control (docs/security.md) ----------------------------------------------
    # PEM files for tls/HOST:PORT endpoints: the CA that peers' certificates must chain to, and this
    # instance's certificate + private key (one identity, to listen and to connect with).
    tls_root_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_mtls: bool = True  # a tls/ listener requires a client certificate chained to tls_root_ca
    tls_verify_name: bool = True  # connecting: the listener's certificate must name the host dialled
    # Robot id -> certificate common name allowed to use <prefix>/<robot>/** (Zenoh ACL, default deny),
    # e.g. VANP_ZENOH_ACL=r1=robot-r1,r2=robot-r2. Needs mutual TLS; the node then serves exactly these robots
    # when VANP_ZENOH_ROBOTS is empty.
    acl: Annotated[dict[str, str], NoDecode] = Field(default_factory=dict)
    # Certificate common names allowed every key (other vanp nodes, a router, the operator's tools).
    acl_admins: Annotated[list[str], NoDecode] = Field(default_factory=list)

    # --- keys ---------------------------------------------------------------------------------
    prefix: str = "vanp"  # keys are <prefix>/<robot>/{predict,observation,trajectory,camera,goal,error}
    # Robot ids this node serves; empty = any robot (keys declared with a '*' chunk).
    robots: Annotated[list[str], NoDecode] = Field(default_factory=list)

    # --- live stream --------------------------------------------------------------------------
    watchdog_s: float = Field(default=1.0, gt=0.0)  # no frame for this long -> stop trajectory flagged stale
    forget_s: float = Field(default=300.0, gt=0.0)  # a stale robot's state is dropped after this long
    max_robots: int = Field(default=1024, ge=1)  # streaming windows kept at once
    stream_max_batch: int = Field(default=32, ge=1, le=1024)  # frames per encoder run (across robots)
    stream_queue: int = Field(default=4096, ge=1)  # camera/goal messages waiting; beyond -> dropped, counted
    # A frame that waited longer than this (s, since arrival) is shed: under overload robots get fewer but
    # fresh trajectories (missed slots hold the previous embedding) instead of ever-later ones.
    stream_max_age_s: float = Field(default=0.5, gt=0.0)
    # Model threads: each runs the encoder on its own batch (runs overlap on the cores; windows and answers
    # keep arrival order). 1 = the node before they overlapped (one model thread); bench/run.py zenoh compares.
    stream_workers: int = Field(default=2, ge=1, le=16)

    # --- requests (predict queries, observations) ---------------------------------------------
    request_workers: int = Field(default=1, ge=1, le=64)  # threads running predict (ORT sessions are shared)
    request_queue: int = Field(default=64, ge=1)  # waiting queries/observations; beyond -> "busy" error

    # --- ROS 2 interop (off by default) -------------------------------------------------------
    # robot id -> bridge namespace ("" for a bridge without namespace), e.g. {"robot1": "robot1"}.
    ros2: Annotated[dict[str, str], NoDecode] = Field(default_factory=dict)
    ros2_camera_topic: str = CAMERA_TOPIC  # sensor_msgs/msg/CompressedImage or Image
    ros2_goal_topic: str = GOAL_TOPIC  # geometry_msgs/msg/PoseStamped or PointStamped, in the base frame
    ros2_cmd_vel_topic: str = CMD_VEL_TOPIC  # TwistStamped (or Twist) out: the first action
    ros2_path_topic: str = PATH_TOPIC  # nav_msgs/msg/Path out (the waypoints)
    # The robot's base frame: a goal in any other frame is refused (no TF); TwistStamped and Path carry it.
    ros2_frame_id: str = Field(default="base_link", min_length=1)
    # bridge: zenoh-bridge-ros2dds (untyped keys); rmw_zenoh: the robot runs rmw_zenoh_cpp (typed keys,
    # attachments, liveliness tokens; docs/ros2.md).
    ros2_transport: Literal["bridge", "rmw_zenoh"] = "bridge"
    # Jazzy's diff_drive_controller reads TwistStamped; Twist for controllers and drivers that read Twist.
    ros2_cmd_vel_type: Literal["TwistStamped", "Twist"] = "TwistStamped"
    # auto: rmw_zenoh by the type in the key, bridge by the topic name (.../compressed = CompressedImage).
    ros2_camera_type: Literal["auto", "CompressedImage", "Image"] = "auto"
    ros2_domain_id: int = Field(default=0, ge=0, le=232)  # rmw_zenoh: the robots' ROS_DOMAIN_ID
    ros2_distro: Literal["humble", "jazzy", "kilted", "rolling"] = "jazzy"  # rmw_zenoh: type hashes in keys
    ros2_node_name: str = "vanp"  # rmw_zenoh: the ROS node the node announces in each robot's namespace

    @field_validator("connect", "listen", "cfg", "robots", "acl_admins", mode="before")
    @classmethod
    def _lists(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("robots")
    @classmethod
    def _check_robots(cls, value: list[str]) -> list[str]:
        for robot in value:
            check_robot_id(robot)
        return list(dict.fromkeys(value))

    @field_validator("ros2", mode="before")
    @classmethod
    def _ros2(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("{"):
                return json.loads(text)
            return dict(parse_mapping(part) for part in _split_list(text))
        if isinstance(value, list | tuple):
            return dict(parse_mapping(part) for part in value)
        return value

    @field_validator("ros2")
    @classmethod
    def _check_ros2(cls, value: dict[str, str]) -> dict[str, str]:
        return {check_robot_id(robot): parse_namespace(ns) for robot, ns in value.items()}

    @field_validator("acl", mode="before")
    @classmethod
    def _acl(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("{"):
                return json.loads(text)
            value = _split_list(text)
        if isinstance(value, list | tuple):
            out = {}
            for part in value:
                robot, sep, cn = str(part).partition("=")
                if not sep:
                    raise ValueError(f"acl entries are ROBOT=CERT_COMMON_NAME, got {part!r}")
                out[robot.strip()] = cn.strip()
            return out
        return value

    @field_validator("acl")
    @classmethod
    def _check_acl(cls, value: dict[str, str]) -> dict[str, str]:
        for robot, cn in value.items():
            check_robot_id(robot)
            if not cn:
                raise ValueError(f"acl: robot {robot!r} has an empty certificate common name")
        return value

    @field_validator("tls_root_ca", "tls_cert", "tls_key")
    @classmethod
    def _check_pem(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @model_validator(mode="after")
    def _check_security(self) -> ZenohSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together (a certificate and its private key)")
        if self.acl or self.acl_admins:
            missing = [n for n in ("tls_root_ca", "tls_cert", "tls_key") if getattr(self, n) is None]
            if missing or not self.tls_mtls:
                raise ValueError("acl needs mutual TLS (it matches certificate common names): set "
                                 + (", ".join(missing) if missing else "tls_mtls=true"))
            unknown = [r for r in self.robots if r not in self.acl]
            if self.acl and unknown:
                raise ValueError(f"robots {unknown} have no acl entry (no certificate could use their keys)")
            if self.acl and not self.robots:
                self.robots = list(self.acl)
        return self

    @property
    def tls(self) -> bool:
        """True when a TLS identity or CA is configured."""
        return self.tls_root_ca is not None or self.tls_cert is not None

    @field_validator("ros2_node_name")
    @classmethod
    def _check_node_name(cls, value: str) -> str:
        return check_node_name(value)

    @field_validator("mode")
    @classmethod
    def _check_mode(cls, value: str | None) -> str | None:
        if value is not None and value not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {value!r}")
        return value

    @field_validator("prefix")
    @classmethod
    def _check_prefix(cls, value: str) -> str:
        value = value.strip("/")
        if not _PREFIX_RE.match(value):
            raise ValueError(f"prefix {value!r} must be one or more key chunks without wildcards, e.g. 'vanp'")
        return value

    @field_validator("cfg")
    @classmethod
    def _check_cfg(cls, value: list[str]) -> list[str]:
        for item in value:
            if ":" not in item:
                raise ValueError(f"--cfg expects KEY:JSON5_VALUE (e.g. 'transport/shared_memory/enabled:false'), got {item!r}")
        return value
