"""A server put together with its inputs and outputs, as hanim-serve runs it, for Python users too.

:func:`performers` turns ``NAME[:PORT[:CALIBRATION]]`` specs and per-performer body settings into
:class:`~hanim_tools.mutup.config.PerformerSpec` objects; :func:`tracker_source`,
:func:`vmc_server` and :func:`edge_server` give the server's configuration and sources for SlimeVR
trackers, a VMC sender and a NATS edge (the edge's skeleton is its origin's, and one edge serves
performers of one skeleton); :func:`serve` runs a server until it is told to stop, publishing to NATS
if asked. Each takes a base :class:`~hanim_tools.mutup.config.ServerConfig` for what every server has
(addresses, limits, the secret).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import resource
from pathlib import Path
from typing import Mapping

from hanim_tools import files
from hanim_tools.aio import cancel_and_wait
from hanim_tools.adapters.nats_edge import Edge
from hanim_tools.adapters.natsbus import NatsOptions, Publisher, connect, fetch_layout
from hanim_tools.adapters.slimevr import load_assignments
from hanim_tools.adapters.slimevr_input import SlimeVRInput
from hanim_tools.adapters.vmc_input import VmcInput
from hanim_tools.errors import HanimError
from hanim_tools.mutup import events as E
from hanim_tools.mutup.config import PerformerSpec, ServerConfig
from hanim_tools.mutup.server import MutupServer
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS, ANDY15_PARENTS, world_pose

__all__ = ["performers", "tracker_source", "vmc_server", "edge_server", "serve", "listen_error", "raise_file_limit"]

log = logging.getLogger("hanim_tools")


def performers(specs: list[str], base_port: int, *, trackers: bool = False, bodies: Mapping | None = None,
               smoothing: Mapping | None = None, prediction: Mapping | None = None) -> list[PerformerSpec]:
    """The performers of ``NAME[:PORT[:CALIBRATION]]`` specs (ports from ``base_port``, 20 apart), each with
    its own body, smoothing and prediction where the maps name it. Tracker sets (``trackers``) have no
    sensor ports: their trackers go on "performer/joint". A map naming no performer is an error."""
    own = {"body": dict(bodies or {}), "smoothing": dict(smoothing or {}), "prediction": dict(prediction or {})}
    out = []
    for k, spec in enumerate(specs):
        name, port, cal_file = PerformerSpec.parse(spec, k, base_port)
        kw = {key: values.pop(name, None) for key, values in own.items()}
        out.append(PerformerSpec(name, **kw) if trackers else
                   PerformerSpec(name, port, files.read_calibration(cal_file), **kw))
    for key, left in own.items():
        if left:
            raise HanimError(f"--{key} names a performer that is not one: {', '.join(sorted(left))}")
    return out


def tracker_source(cfg: ServerConfig, port: int, trackers_file: str | None = None, pin: bool = False) -> SlimeVRInput:
    """SlimeVR trackers on UDP ``port``, their assignments kept in ``trackers_file`` (read if it exists)."""
    assignments = None
    if trackers_file and Path(trackers_file).exists():
        assignments = load_assignments(files.read_config(trackers_file, "trackers file"), trackers_file)
    return SlimeVRInput(bind=cfg.sensor_bind, port=port, assignments=assignments, save_path=trackers_file, pin=pin)


def vmc_server(base: ServerConfig, port: int) -> tuple[ServerConfig, list]:
    """One performer whose pose another app solves and sends as VMC on UDP ``port``: Andy's skeleton, its
    body as Andy's joint places."""
    offsets = ANDY15_OFFSETS
    identity = [[1.0, 0.0, 0.0, 0.0]] * len(offsets)
    _, places = world_pose(identity, offsets, ANDY15_PARENTS)
    shape = E.BodyShape(1.75, (), tuple(map(tuple, offsets)))
    cfg = dataclasses.replace(base, layout="none", names=ANDY15_NAMES, parents=ANDY15_PARENTS, estimator="vmc",
                              calibrated=True, performers=(PerformerSpec(E.DEFAULT_PERFORMER, shape=shape),))
    return cfg, [VmcInput(bind=cfg.sensor_bind, port=port, places=dict(zip(ANDY15_NAMES, places)))]


async def edge_server(base: ServerConfig, nats: NatsOptions, names: list[str], prefix: str = "hanim"
                      ) -> tuple[ServerConfig, list]:
    """An edge: the performers ``names`` that an origin publishes on NATS, served as its own. Their layouts
    are the origin's (asked for, else its next layout event); they must share one skeleton."""
    watchers: list = []
    nc = await connect(nats, watchers=watchers)
    try:
        layouts = [await fetch_layout(nc, prefix, n, signer=nats.signer()) for n in names]
        lay = layouts[0]
        if any(la.names != lay.names or la.parents != lay.parents for la in layouts):
            raise HanimError("an edge serves performers of one skeleton; these differ: " + ", ".join(names))
    except HanimError:
        await nc.close()
        raise
    cfg = dataclasses.replace(
        base, layout="none", names=lay.names, parents=lay.parents, rate_hz=lay.rate, estimator=lay.estimator,
        calibrated=lay.calibrated, performers=tuple(PerformerSpec(n, shape=la.body_of(n)) for n, la in zip(names, layouts)))
    origin_ids = {n: la.roster.id_of(n) for n, la in zip(names, layouts)}
    return cfg, [Edge(nc, names, prefix, watchers, origin_ids=origin_ids, signer=nats.signer())]


def listen_error(exc: OSError, bind: str, port: int) -> str:
    """Why a server could not listen, naming the address (a UDP sensor port names itself)."""
    text = exc.strerror or str(exc)
    if "UDP " in text or "address (" in str(exc):
        return str(exc) if "address (" in str(exc) else text
    return f"{bind}:{port} (TCP control and UDP data): {text}"


def raise_file_limit(want: int) -> None:
    """Each client holds a TCP socket; raise the soft descriptor limit toward what the limits need."""
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        target = want if hard == resource.RLIM_INFINITY else min(want, hard)
        if soft != resource.RLIM_INFINITY and soft < target:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ValueError, OSError) as exc:
        log.warning("cannot raise the open-file limit: %s", exc)


async def serve(cfg: ServerConfig, sources: list, stop: asyncio.Event, *, publish: NatsOptions | None = None,
                prefix: str = "hanim", done: asyncio.Event | None = None) -> None:
    """A server of ``cfg`` reading ``sources``, until ``stop`` is set (or ``done``: a replay that has sent
    its last frame, whose last frames then leave before the clients are told goodbye); with ``publish``,
    every frame and event also goes to NATS under ``prefix``. A port that cannot be bound is a one-line
    HanimError."""
    raise_file_limit(2 * (cfg.max_clients + cfg.pending_pool()) + 64)
    server = MutupServer(cfg, sources)
    try:
        await server.start()
    except OSError as exc:
        raise HanimError(f"cannot listen: {listen_error(exc, cfg.bind, cfg.port)}") from exc
    publisher = None
    try:
        if publish is not None:
            publisher = Publisher(server.feed, await connect(publish), prefix, signer=publish.signer())
            await publisher.start()
        waits = [asyncio.ensure_future(e.wait()) for e in (stop, done) if e is not None]
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_and_wait(*waits)
        if done is not None and done.is_set():
            await asyncio.sleep(0.2)
        else:
            log.info("shutting down")
    finally:
        if publisher is not None:
            await publisher.close()
        await server.close()
