"""Telemetry over Zenoh: state, image and event streams, liveliness, queryables, commands.

Key expressions, with ``<robot>`` = :attr:`TelemetryConfig.robot`:

==========================  ==========================================================
``vscbf/<robot>/state``     JSON ``vscbf.state/1``, every control cycle
``vscbf/<robot>/image``     a JPEG thumbnail; JSON ``vscbf.image/1`` in the attachment;
                            at most :attr:`TelemetryConfig.image_max_hz`
``vscbf/<robot>/event``     JSON ``vscbf.event/1``
``vscbf/<robot>/alive``     liveliness token, present while the session is open
``vscbf/<robot>/status``    queryable, JSON ``vscbf.status/1`` (latest snapshot)
``vscbf/<robot>/config``    queryable, JSON ``vscbf.config/1``
``vscbf/<robot>/cmd``       subscriber, only with ``commands_enabled``: ``pause``,
                            ``resume``, ``stop`` (plain text or JSON ``vscbf.cmd/1``)
==========================  ==========================================================

One module per concept: :mod:`~vscbf_service.telemetry.messages` (schemas, fields and
their units, encoders), :mod:`~vscbf_service.telemetry.commands` (parsing, the inbox the
loop polls), :mod:`~vscbf_service.telemetry.access` (the session's Zenoh configuration
and access control), :mod:`~vscbf_service.telemetry.publisher` (queues and the thread
that owns the session) and :mod:`~vscbf_service.telemetry.thumbnail` (the image stream's
overlays and JPEG). The ``[telemetry]`` schema is :class:`vscbf_service.config.TelemetryConfig`.

Commands are off by default. When on, the service's Zenoh config carries an access
control list (:func:`~vscbf_service.telemetry.access.access_control`) that admits
``put`` on ``vscbf/<robot>/cmd`` only from the Zenoh IDs in ``allowed_command_peers``;
every peer may still subscribe and query within ``vscbf/<robot>/**``.
"""

from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.telemetry.access import access_control, zenoh_config, zenoh_config_dict
from vscbf_service.telemetry.commands import Command, CommandInbox, parse_command
from vscbf_service.telemetry.messages import (
    COMMAND_FIELDS,
    CONFIG_FIELDS,
    CONSTRAINT_FIELDS,
    ESTIMATOR_FIELDS,
    EVENT_FIELDS,
    IMAGE_FIELDS,
    SCHEMA_CMD,
    SCHEMA_CONFIG,
    SCHEMA_EVENT,
    SCHEMA_IMAGE,
    SCHEMA_STATE,
    SCHEMA_STATUS,
    STATE_FIELDS,
    STATUS_FIELDS,
    CycleContext,
    event_message,
    state_message,
)
from vscbf_service.telemetry.publisher import TelemetryCounters, TelemetryPublisher
from vscbf_service.telemetry.thumbnail import ImageWorker, jpeg_thumbnail

__all__ = [
    "COMMAND_FIELDS",
    "CONFIG_FIELDS",
    "CONSTRAINT_FIELDS",
    "ESTIMATOR_FIELDS",
    "EVENT_FIELDS",
    "IMAGE_FIELDS",
    "SCHEMA_CMD",
    "SCHEMA_CONFIG",
    "SCHEMA_EVENT",
    "SCHEMA_IMAGE",
    "SCHEMA_STATE",
    "SCHEMA_STATUS",
    "STATE_FIELDS",
    "STATUS_FIELDS",
    "Command",
    "CommandInbox",
    "CycleContext",
    "ImageWorker",
    "TelemetryConfig",
    "TelemetryCounters",
    "TelemetryPublisher",
    "access_control",
    "event_message",
    "jpeg_thumbnail",
    "parse_command",
    "state_message",
    "zenoh_config",
    "zenoh_config_dict",
]
