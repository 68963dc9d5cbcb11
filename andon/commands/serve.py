"""`andon serve`: run the relighting service (stream and control WebSockets, REST, the
operator page). Every flag is also an environment variable ``ANDON_<FLAG>``; the flag wins.
With no token configured the service binds to loopback only and says so."""

from __future__ import annotations

import argparse


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", help="scene bundle folder or scene.json (default: the demo)")
    parser.add_argument("--host", help="address to bind (default 127.0.0.1; ANDON_HOST)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000; ANDON_PORT)")
    parser.add_argument(
        "--data-dir", help="database and scene files (default ./andon-data; ANDON_DATA_DIR)"
    )
    parser.add_argument(
        "--renderer",
        choices=("auto", "gl", "reference", "null"),
        help="back end (default auto; null echoes the frames unrelit, for benchmarks)",
    )
    parser.add_argument("--operator-token", help="token for edits (ANDON_OPERATOR_TOKEN)")
    parser.add_argument("--viewer-token", help="token for streaming (ANDON_VIEWER_TOKEN)")
    parser.add_argument(
        "--cors-origins",
        type=lambda s: tuple(x.strip() for x in s.split(",") if x.strip()),
        help="comma-separated origins allowed cross-site (default none; ANDON_CORS_ORIGINS)",
    )
    parser.add_argument(
        "--store",
        help="where the lighting state, presets and scene records live: sqlite (default, "
        "embedded in --data-dir) or a Redis URL such as redis://host:6379/0 shared by several "
        "nodes, which then need one shared --data-dir for scene files (ANDON_STORE; see "
        "docs/cluster.md)",
    )
    parser.add_argument("--log-level", help="uvicorn log level (default info)")


def run(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from andon.server.app import create_app, websocket_options
    from andon.server.settings import load_settings

    settings = load_settings(args)
    if settings.scene is not None:
        from andon.engine.bundle import load_bundle

        load_bundle(settings.scene)  # a bad bundle is an InputError before anything starts
    host = settings.effective_host()
    note = settings.binding_note()
    if note:
        print(f"andon serve: {note}", flush=True)
    if settings.shared_store:
        from andon.server.settings import redact_url

        print(
            f"andon serve: shared store {redact_url(settings.store)} (key prefix "
            f"{settings.store_prefix}), scene files in {settings.data_dir}",
            flush=True,
        )
    shown = f"[{host}]" if ":" in host else host
    print(f"andon serve: operator page at http://{shown}:{settings.port}/", flush=True)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s"
    )
    config = uvicorn.Config(
        create_app(settings),
        host=host,
        port=settings.port,
        log_level=settings.log_level,
        lifespan="on",
        # the access log would print stream URLs with their ?token= query
        access_log=False,
        **websocket_options(settings),
    )
    uvicorn.Server(config).run()
    return 0
