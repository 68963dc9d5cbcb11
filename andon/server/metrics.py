"""Prometheus metrics of one service instance (its own registry, so several apps in one
process — tests — never share counters). Served at ``GET /metrics``.

Names (all prefixed ``andon_``):

- ``frames_received_total{role}``, ``frames_relit_total{role}`` — stream frames in and out;
- ``frames_dropped_total{reason}`` — superseded, busy, slow_client, scene_changed;
- ``bad_messages_total{code}`` — stream messages answered with an error;
- ``sessions_closed_total{reason}`` — stream sessions ended (normal, flood, error, ...);
- ``stage_seconds{stage}`` — histogram of decode, queue, render, encode and total per frame;
- ``sessions{role}`` — open stream sessions; ``control_subscribers`` — open control sockets;
- ``state_version`` — the lighting state's version; ``edits_total{result}`` — accepted,
  stale, invalid, unknown, conflict; ``frame_queue_depth`` — frames waiting for the engine;
- ``uploads_total{result}`` — scene uploads accepted or refused;
- ``store_up`` — 1 while the store answers, 0 while this node is degraded (docs/cluster.md);
  ``store_failures_total`` — failed store calls and (re)connection attempts;
  ``store_resyncs_total{reason}`` — whole-state re-reads (start, reconnect, gap, conflict,
  behind, recheck, heal); ``store_conflicts_total`` — commits another node won first.
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

STAGES = ("decode", "queue", "render", "encode", "total")
_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5, 10.0)


class Metrics:
    """The service's metrics on a private registry."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.frames_received = Counter(
            "andon_frames_received", "Stream frames received", ["role"], registry=r
        )
        self.frames_relit = Counter(
            "andon_frames_relit", "Relit frames sent back", ["role"], registry=r
        )
        self.frames_dropped = Counter(
            "andon_frames_dropped", "Frames dropped (latest frame wins)", ["reason"], registry=r
        )
        self.bad_messages = Counter(
            "andon_bad_messages", "Stream messages refused with an error", ["code"], registry=r
        )
        self.sessions_closed = Counter(
            "andon_sessions_closed", "Stream sessions ended", ["reason"], registry=r
        )
        self.stage_seconds = Histogram(
            "andon_stage_seconds",
            "Per-frame time spent in each server stage (seconds)",
            ["stage"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.sessions = Gauge("andon_sessions", "Open stream sessions", ["role"], registry=r)
        self.control_subscribers = Gauge(
            "andon_control_subscribers", "Open control WebSocket subscribers", registry=r
        )
        self.state_version = Gauge(
            "andon_state_version", "Version of the lighting state", registry=r
        )
        self.edits = Counter("andon_edits", "Lighting-state edits", ["result"], registry=r)
        self.frame_queue_depth = Gauge(
            "andon_frame_queue_depth", "Frames waiting for the engine thread", registry=r
        )
        self.uploads = Counter("andon_uploads", "Scene uploads", ["result"], registry=r)
        self.store_up = Gauge(
            "andon_store_up", "1 while the store answers, 0 while degraded", registry=r
        )
        self.store_failures = Counter(
            "andon_store_failures", "Failed store calls and connection attempts", registry=r
        )
        self.store_resyncs = Counter(
            "andon_store_resyncs", "Whole-state re-reads from the store", ["reason"], registry=r
        )
        self.store_conflicts = Counter(
            "andon_store_conflicts", "Commits that another node won first", registry=r
        )
        self.store_up.set(1)
        for role in ("hmd", "observer"):
            self.sessions.labels(role)
            self.frames_received.labels(role)
            self.frames_relit.labels(role)
        for stage in STAGES:
            self.stage_seconds.labels(stage)

    def observe_ms(self, stage: str, ms: float) -> None:
        self.stage_seconds.labels(stage).observe(ms / 1e3)

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)
