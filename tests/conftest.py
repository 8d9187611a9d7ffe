"""Fixtures shared by every test module."""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import luigi
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The project's root folder (the one holding data/, tasks/, models/)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """`../shared` beside the project (real photos, labels, models); skips the test when absent."""
    path = (REPO_ROOT / ".." / "shared").resolve()
    if not path.is_dir():
        pytest.skip(f"{path} is absent (shared data sits beside the project in development and CI)")
    return path


@contextlib.contextmanager
def _builtin_scene_size(views: int, width: int, height: int):
    config = luigi.configuration.get_config()
    if not config.has_section("BuiltinScene"):
        config.add_section("BuiltinScene")
    saved = {key: config.get("BuiltinScene", key, None) for key in ("views", "width", "height")}
    for key, value in (("views", views), ("width", width), ("height", height)):
        config.set("BuiltinScene", key, str(value))
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                config.remove_option("BuiltinScene", key)
            else:
                config.set("BuiltinScene", key, value)


@pytest.fixture(scope="session")
def builtin_scene_size():
    """A context manager that renders the built-in scene at a test size while it is open, set the
    way luigi.cfg would set it: `with builtin_scene_size(views, width, height): ...`."""
    return _builtin_scene_size


@pytest.fixture(scope="session")
def small_scene(tmp_path_factory) -> Path:
    """The built-in scene rendered once as a user's dataset folder (6 views, 320x240, with labels/,
    camera.txt and gt/); tests copy it before changing anything in it."""
    from scenes.synthetic import SceneConfig, generate_scene
    root = tmp_path_factory.mktemp("scene") / "facade"
    generate_scene(root, SceneConfig(n_views=6, width=320, height=240))
    return root


@pytest.fixture(scope="session")
def street_scene(tmp_path_factory) -> Path:
    """The built-in street (layout "street", evaluation seed 1000) rendered once: 16 views, 320x240."""
    from scenes.synthetic import SceneConfig, generate_scene
    root = tmp_path_factory.mktemp("street") / "street"
    generate_scene(root, SceneConfig(seed=1000, n_views=16, width=320, height=240, layout="street"))
    return root


CHROMIUM = Path("/usr/bin/chromium")
# headless, no GPU: WebGL on SwiftShader; nothing that reaches for the network
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="session")
def browser():
    """Debian's Chromium driven by Playwright (`make test` installs both); skips when absent."""
    if not CHROMIUM.is_file():
        pytest.skip(f"{CHROMIUM} is absent: `make test` installs Debian's chromium")
    playwright_api = pytest.importorskip("playwright.sync_api")
    with playwright_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def open_page(browser):
    """`open_page(path)` loads a local file in a fresh page; returns (page, problems), where
    problems collects console errors, uncaught exceptions and any request that would leave the
    machine (a self-contained page makes none), as they happen."""
    contexts = []

    def load(path: Path):
        context = browser.new_context(viewport={"width": 1280, "height": 900})
        contexts.append(context)
        page = context.new_page()
        problems = []
        page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)
        page.on("pageerror", lambda error: problems.append(str(error)))
        page.on("request", lambda request: None if request.url.startswith(("file:", "data:", "blob:"))
                else problems.append(f"request to {request.url}"))
        page.goto(Path(path).resolve().as_uri())
        return page, problems

    yield load
    for context in contexts:
        context.close()


@pytest.fixture
def luigid(tmp_path):
    """A real luigid on a free loopback port (state and log in tmp_path), stopped after the test;
    yields the port. Skips when luigid is not beside the test's Python."""
    program = Path(sys.executable).with_name("luigid")
    if not program.is_file():
        pytest.skip(f"no luigid beside {sys.executable}")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([str(program), "--address", "127.0.0.1", "--port", str(port), "--state-path",
                               str(tmp_path / "state.pickle"), "--logdir", str(tmp_path)], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
                break
            assert time.monotonic() < deadline, "luigid did not start"
            time.sleep(0.1)
        yield port
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(30)
