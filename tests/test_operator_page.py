"""The operator page in a real headless Chromium (Debian's `chromium`, driven by
Playwright's sync API): an edit made in one page reaches a streaming client's next frame
and a second page; dragging on the plan, solo/mute, presets, the illuminance probe, the
false-colour scale and reconnection after a lost connection.

A missing Chromium fails these tests (CI installs it: `apt-get install chromium`)."""

from __future__ import annotations

import asyncio
import json
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import BrowserContext, Page, expect, sync_playwright
from test_server_harness import (
    VIEW,
    Running,
    decode,
    frame,
    hello,
    serving,
    tiny_scene,
)
from websockets.sync.client import ClientConnection, connect

from andon import protocol as p


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TIMEOUT_MS = 15_000
OFF = re.compile(r"\boff\b")


@pytest.fixture
def browser() -> Iterator[BrowserContext]:
    assert CHROMIUM.is_file(), (
        f"Debian's chromium is needed at {CHROMIUM} (apt-get install chromium); "
        "these tests fail rather than skip without it"
    )
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=ARGS
        )
        context.set_default_timeout(TIMEOUT_MS)
        try:
            yield context
        finally:
            context.close()


def _open(context: BrowserContext, running: Running) -> Page:
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(running.url + "/")
    expect(page.locator("#status")).to_have_text("connected")
    expect(page.locator('#lights li[data-id="key"]')).to_be_visible()
    page.errors = errors  # type: ignore[attr-defined]
    return page


def _relit(ws: ClientConnection, seq: int) -> p.Relit:
    ws.send(frame(seq))
    while True:
        m = p.decode(ws.recv(timeout=20))  # type: ignore[arg-type]
        if isinstance(m, p.Relit) and m.seq == seq:
            return m


def _state(running: Running) -> dict[str, object]:
    with running.client() as c:
        return dict(c.get("/api/state").json())


def test_an_edit_in_the_page_reaches_a_stream_and_another_page(
    browser: BrowserContext,
    service: Running,
) -> None:
    one, two = _open(browser, service), _open(browser, service)
    with connect(service.ws + "/ws/stream", max_size=None, open_timeout=10) as ws:
        ws.send(hello(views=(VIEW,)))
        assert isinstance(p.decode(ws.recv(timeout=10)), p.Welcome)  # type: ignore[arg-type]
        before = _relit(ws, 1)

        one.locator('#lights li[data-id="key"] .name').click()
        one.fill("#f-intensity", "400")
        one.press("#f-intensity", "Tab")
        expect(two.locator("#f-intensity")).to_have_value("400")  # no reload
        expect(two.locator("#version")).to_have_text(str(before.state_version + 1))

        after = _relit(ws, 2)
    assert after.state_version == before.state_version + 1
    a = decode(before.views[0].jpeg).astype(int)
    b = decode(after.views[0].jpeg).astype(int)
    brighter = (b - a).max(axis=2)
    assert brighter.max() > 50, "the pixels near the light brighten"
    # and only where the light reaches: the far top of the frame barely changes
    assert np.median(brighter[:4]) < brighter.max() / 4
    assert one.errors == [] and two.errors == []  # type: ignore[attr-defined]


def test_drag_on_the_plan_solo_mute_and_presets(browser: BrowserContext, service: Running) -> None:
    one, two = _open(browser, service), _open(browser, service)
    start = one.evaluate("andon.planPoint(0.6, -0.6)")
    end = one.evaluate("andon.planPoint(-0.8, -0.2)")
    one.mouse.move(start["x"], start["y"])
    one.mouse.down()
    one.mouse.move((start["x"] + end["x"]) / 2, (start["y"] + end["y"]) / 2, steps=5)
    one.mouse.move(end["x"], end["y"], steps=5)
    one.mouse.up()
    expect(two.locator("#f-pos-x")).to_have_value("-0.8", timeout=TIMEOUT_MS)
    light = _state(service)["state"]["lights"][0]  # type: ignore[index]
    assert abs(light["position"][0] + 0.8) < 0.02 and abs(light["position"][1] + 0.2) < 0.02
    assert light["position"][2] == 0.8  # a drag on the plan keeps the height

    one.locator('#lights li[data-id="key"] button[data-role="mute"]').click()
    expect(two.locator('#lights li[data-id="key"]')).to_have_class(OFF)
    assert _state(service)["mute"] == ["key"]
    one.locator('#lights li[data-id="key"] button[data-role="mute"]').click()
    expect(two.locator('#lights li[data-id="key"]')).not_to_have_class(OFF)

    one.select_option("#new-kind", "spot")
    one.fill("#new-id", "spot1")
    one.click("#add-light")
    expect(two.locator('#lights li[data-id="spot1"]')).to_be_visible()
    one.locator('#lights li[data-id="spot1"] button[data-role="solo"]').click()
    expect(two.locator('#lights li[data-id="key"]')).to_have_class(OFF)
    expect(one.locator("#editor")).to_have_attribute("data-kind", "spot")
    one.fill("#f-outer", "35")
    one.press("#f-outer", "Tab")
    expect(two.locator('#lights li[data-id="spot1"]')).to_be_visible()

    one.fill("#preset-name", "cue-a")
    one.click("#preset-save")
    expect(two.locator('#presets li[data-name="cue-a"]')).to_be_visible()
    one.locator('#lights li[data-id="spot1"] button[data-role="remove"]').click()
    expect(two.locator('#lights li[data-id="spot1"]')).to_have_count(0)
    one.fill("#preset-fade", "0")
    two.locator('#presets li[data-name="cue-a"] button[data-role="recall"]').click()
    expect(one.locator('#lights li[data-id="spot1"]')).to_be_visible()
    spot = [x for x in _state(service)["state"]["lights"] if x["id"] == "spot1"]  # type: ignore[index]
    assert spot and spot[0]["outer_angle"] == 35.0
    assert one.errors == [] and two.errors == []  # type: ignore[attr-defined]


def test_probe_false_colour_and_reconnection(browser: BrowserContext, service: Running) -> None:
    page = _open(browser, service)
    expect(page.locator("#preview-img")).to_have_attribute(
        "data-version", str(service.services.live.version)
    )
    page.locator("#preview-img").click(position={"x": 150, "y": 160})
    row = page.locator('#probe tr[data-row="light key"]')
    expect(row).to_be_visible()
    lux = float(row.locator("td.num").inner_text().split()[0])
    total = float(page.locator('#probe tr[data-row="total"] td.num').inner_text().split()[0])
    assert lux > 0 and total > lux
    probe = page.evaluate("andon.lastProbe")
    assert probe["layer"] == "surface" and probe["material"] == "m"
    assert (
        abs(sum(x["lux"] for x in probe["lights"]) + probe["real"]["lux"] - probe["total"]["lux"])
        < 1e-6
    )

    page.select_option("#mode", "falsecolor")
    expect(page.locator("#scalebar")).to_be_visible()
    expect(page.locator("#scalebar-ticks")).to_contain_text("lx")
    page.screenshot(path=str(Path(tempfile.gettempdir()) / "andon-operator-page.png"))

    # the service drops every control connection: the page says so and reconnects
    svc = service.services
    asyncio.run_coroutine_threadsafe(svc.hub.close_all(), svc.loop).result(10)
    expect(page.locator("#status")).to_contain_text("reconnecting")
    expect(page.locator("#status")).to_have_text("connected")
    assert page.evaluate("andon.reconnects") >= 1
    with service.client() as c:
        c.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [0.25, 0.5, 0.75]}]})
    expect(page.locator("#tone-b")).to_have_value("0.75")
    assert page.errors == []  # type: ignore[attr-defined]
    assert json.dumps(probe)
