"""The remote Zenoh dashboard (``vscbf dashboard``): a live web page of the robots' telemetry.

The dashboard joins the robots' Zenoh network (:class:`ZenohLink`), keeps bounded
histories per robot (:class:`Fleet`, :class:`RingBuffer`, :class:`BucketRing`) and serves
a page with its own assets on localhost (:class:`DashboardServer`). :class:`Dashboard`
puts the three together. See docs/dashboard.md.
"""

from vscbf_service.dashboard.app import Dashboard
from vscbf_service.dashboard.config import DEFAULT_CONNECT, DashboardConfig
from vscbf_service.dashboard.errors import CommandRefusedError, DashboardError, UnknownRobotError
from vscbf_service.dashboard.fleet import CommandAvailability, Fleet, FleetLimits, downsample
from vscbf_service.dashboard.link import LinkStatus, ZenohLink
from vscbf_service.dashboard.messages import (
    EventRecord,
    ImageMeta,
    StateSample,
    merge_samples,
    parse_event,
    parse_image_meta,
    parse_state,
    split_key,
)
from vscbf_service.dashboard.ring import BucketRing, RingBuffer
from vscbf_service.dashboard.server import DashboardServer

__all__ = [
    "DEFAULT_CONNECT",
    "BucketRing",
    "CommandAvailability",
    "CommandRefusedError",
    "Dashboard",
    "DashboardConfig",
    "DashboardError",
    "DashboardServer",
    "EventRecord",
    "Fleet",
    "FleetLimits",
    "ImageMeta",
    "LinkStatus",
    "RingBuffer",
    "StateSample",
    "UnknownRobotError",
    "ZenohLink",
    "downsample",
    "merge_samples",
    "parse_event",
    "parse_image_meta",
    "parse_state",
    "split_key",
]
