"""The service's YAML configuration, as frozen pydantic models.

Unknown keys are rejected and every value is checked before anything opens: a bad
file gives one line per problem, ``PATH: field.path: what is wrong``, and the daemon
exits with status 2. ``deploy/or.yaml`` documents every key with its unit and default.
The ``filter:`` sections live in ``service/filter_config.py`` and are re-exported here.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from .bus_settings import (
    DEFAULT_KEEP_ALIVE,
    DEFAULT_LEASE_MS,
    DEFAULT_LOW_LATENCY,
    DEFAULT_MODE,
    DEFAULT_MULTICAST_SCOUTING,
    BusSettings,
)
from .core.geometry import is_collinear
from .filter_config import (
    AdaptiveConfig,
    FilterConfig,
    FusionConfig,
    GateConfig,
    OcclusionConfig,
    PositiveFloat,
)
from .filter_config import Section as _Section

__all__ = [
    "AdaptiveConfig",
    "AlertConfig",
    "ArrayConfig",
    "ConfigError",
    "FilterConfig",
    "FusionConfig",
    "GateConfig",
    "LimitsConfig",
    "LoadedConfig",
    "MetricsConfig",
    "MetricsTLSConfig",
    "OcclusionConfig",
    "OverloadConfig",
    "ServiceConfig",
    "ZenohConfig",
    "load_config",
]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vector3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]

_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


class _UniqueKeyLoader(yaml.SafeLoader):
    """A safe YAML loader that refuses a key given twice in one mapping.

    Plain PyYAML keeps the last of two equal keys, so a second ``alerts:`` section would
    silently replace the first.
    """


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict[object, object]:
    seen: set[object] = set()
    for key_node, _value in node.value:
        key = loader.construct_object(key_node)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


class ConfigError(ValueError):
    """The configuration file is missing, unreadable or invalid (message says where)."""


class AlertConfig(_Section):
    """When the service raises ``missing``, ``lost`` and ``stale``."""

    missing_after_frames: int = Field(2, ge=1)
    lost_after_frames: int = Field(40, ge=1)
    #: At least 10 ms (two frames at 200 fps): the timer looks a fifth of it apart.
    stale_after_s: float = Field(0.1, ge=0.01)
    #: Active alerts are published again this often (``repeat: true``), s.
    repeat_s: float = Field(1.0, ge=0.1, le=3600)

    @model_validator(mode="after")
    def _missing_before_lost(self) -> AlertConfig:
        if self.missing_after_frames > self.lost_after_frames:
            raise ValueError("missing_after_frames must not exceed lost_after_frames")
        return self


class OverloadConfig(_Section):
    """Shedding past capacity: a filtered frame is published within ``max_age_ms`` of its
    arrival in the service, or not at all (``kf_frames_shed_total``, alert ``overload``)."""

    max_age_ms: PositiveFloat = 20.0
    #: ``overload`` clears after this long without a shed frame of the array, s.
    clear_after_s: PositiveFloat = 1.0


class LimitsConfig(_Section):
    """What one publisher or querier can cost the service."""

    #: A raw payload larger than this is rejected as ``malformed`` before decoding.
    max_payload_bytes: int = Field(65_536, ge=1024, le=16 * 2**20)
    #: (tracker, array) streams tracked at once.
    max_streams: int = Field(4096, ge=1, le=65_536)
    #: With ``max_streams`` tracked, a new stream replaces the one silent longest if it
    #: has been silent this long, s.
    forget_after_s: PositiveFloat = 60.0
    #: Arrays listed in one state reply (the rest are counted in ``arrays_total``): each
    #: costs the worker ~0.2 ms per reply at 64 fiducials, hence the bound.
    state_max_arrays: int = Field(256, ge=1, le=1024)
    #: State queries answered per second at most; more wait in a ring of 16 and the
    #: oldest are dropped.
    state_replies_per_s: PositiveFloat = 20.0


class ZenohConfig(_Section):
    """How the service joins the bus and which key prefix it uses.

    With a Zenoh file (``config_file`` or ``--zenoh-config``), only the keys this
    section sets explicitly are applied on top of the file; without one, every key
    takes the value below (``bus_settings.py`` holds the defaults).
    """

    mode: Literal["peer", "client"] = DEFAULT_MODE
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = DEFAULT_MULTICAST_SCOUTING
    low_latency: bool = DEFAULT_LOW_LATENCY
    lease_ms: int = Field(DEFAULT_LEASE_MS, ge=100)
    keep_alive: int = Field(DEFAULT_KEEP_ALIVE, ge=1)
    config_file: Path | None = None
    prefix: str = "kf"

    @field_validator("prefix")
    @classmethod
    def _plain_prefix(cls, value: str) -> str:
        chunks = value.split("/")
        if not all(_KEY_CHUNK.match(chunk) for chunk in chunks):
            raise ValueError("must be key chunks of letters, digits, '_', '-', '.' joined by '/'")
        return value

    def bus_settings(self, base_dir: Path, max_message_bytes: int | None = None) -> BusSettings:
        """The transport's settings; a relative ``config_file`` is relative to the YAML.

        Keys left out of the YAML stay unset (None), so that a Zenoh file speaks for
        them; without a file the transport gives them the same defaults as here.
        """
        config_file = self.config_file
        if config_file is not None and not config_file.is_absolute():
            config_file = base_dir / config_file
        given = self.model_fields_set

        def explicit(name: str) -> Any:
            return getattr(self, name) if name in given else None

        return BusSettings(
            mode=explicit("mode"),
            listen=self.listen,
            connect=self.connect,
            multicast_scouting=explicit("multicast_scouting"),
            low_latency=explicit("low_latency"),
            lease_ms=explicit("lease_ms"),
            keep_alive=explicit("keep_alive"),
            max_message_bytes=max_message_bytes,
            config_file=config_file,
            wait_for_router=True,
        )


class MetricsTLSConfig(_Section):
    """HTTPS for the metrics endpoint (prometheus-client's own TLS); paths are relative
    to the YAML file."""

    certfile: Path
    keyfile: Path
    #: CA that client certificates must chain to (mutual TLS), or None.
    client_cafile: Path | None = None
    #: Refuse scrapers without a certificate from ``client_cafile``.
    client_auth_required: bool = False

    @model_validator(mode="after")
    def _auth_needs_ca(self) -> MetricsTLSConfig:
        if self.client_auth_required and self.client_cafile is None:
            raise ValueError("client_auth_required needs client_cafile")
        return self

    def resolved(self, base_dir: Path) -> MetricsTLSConfig:
        """These settings with relative paths made relative to ``base_dir``."""

        def under(path: Path | None) -> Path | None:
            return path if path is None or path.is_absolute() else base_dir / path

        return self.model_copy(
            update={
                "certfile": under(self.certfile),
                "keyfile": under(self.keyfile),
                "client_cafile": under(self.client_cafile),
            }
        )


class MetricsConfig(_Section):
    """The Prometheus endpoint."""

    port: int = Field(9464, ge=0, le=65535)
    bind: str = "0.0.0.0"
    tls: MetricsTLSConfig | None = None


#: Fiducials of one array closer than this are a typing error (mm): real arrays space
#: them by tens of mm.
MIN_FIDUCIAL_SPACING_MM = 1.0


class ArrayConfig(_Section):
    """A surgical array's geometry (used for pose, occlusion and reconstruction)."""

    name: str
    fiducials: dict[int, Vector3]
    fre_max_mm: PositiveFloat = 0.5

    @field_validator("name")
    @classmethod
    def _one_key_chunk(cls, value: str) -> str:
        # It is matched against the {array} chunk of raw keys.
        if not _KEY_CHUNK.match(value):
            raise ValueError("must be one key chunk: letters, digits, '_', '-', '.'")
        return value

    @field_validator("fiducials")
    @classmethod
    def _rigid_fit_possible(cls, value: dict[int, Vector3]) -> dict[int, Vector3]:
        if len(value) < 3:
            raise ValueError("an array needs at least 3 fiducials for a rigid fit")
        points = list(value.values())
        closest = min(math.dist(a, b) for i, a in enumerate(points) for b in points[i + 1 :])
        if closest < MIN_FIDUCIAL_SPACING_MM:
            raise ValueError(f"two fiducials are {closest:.3g} mm apart: they must be distinct")
        if is_collinear(np.array(points)):  # the fit's own test
            raise ValueError("the fiducials lie on one line: a rigid fit needs a plane")
        return value


class ServiceConfig(_Section):
    """The whole file."""

    filter: FilterConfig = FilterConfig()
    alerts: AlertConfig = AlertConfig()
    overload: OverloadConfig = OverloadConfig()
    limits: LimitsConfig = LimitsConfig()
    zenoh: ZenohConfig = ZenohConfig()
    metrics: MetricsConfig = MetricsConfig()
    arrays: tuple[ArrayConfig, ...] = ()

    @field_validator("arrays")
    @classmethod
    def _unique_names(cls, value: tuple[ArrayConfig, ...]) -> tuple[ArrayConfig, ...]:
        names = [array.name for array in value]
        if len(names) != len(set(names)):
            raise ValueError("array names must be unique")
        return value


class LoadedConfig(BaseModel):
    """A validated configuration with where it came from."""

    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)

    path: Path
    digest: str
    service: ServiceConfig


def _field_path(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(part) for part in loc) or "(top level)"


def load_config(path: Path) -> LoadedConfig:
    """Read and validate ``path``.

    Raises:
        ConfigError: with one ``PATH: field.path: message`` line per problem.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        document = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no objects
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if document is None:
        document = {}
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: (top level): must be a mapping of sections")
    try:
        service = ServiceConfig.model_validate(document)
    except ValidationError as exc:
        lines = [f"{path}: {_field_path(err['loc'])}: {err['msg']}" for err in exc.errors()]
        raise ConfigError("\n".join(lines)) from exc
    config_file = service.zenoh.bus_settings(path.parent).config_file
    if config_file is not None and not config_file.is_file():
        raise ConfigError(f"{path}: zenoh.config_file: no such file: {config_file}")
    tls = service.metrics.tls
    if tls is not None:
        resolved = tls.resolved(path.parent)
        for name in ("certfile", "keyfile", "client_cafile"):
            file = getattr(resolved, name)
            if file is not None and not file.is_file():
                raise ConfigError(f"{path}: metrics.tls.{name}: no such file: {file}")
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]
    return LoadedConfig(path=path, digest=digest, service=service)
