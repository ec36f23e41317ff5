"""/docs renders in a real browser from the service's own files, with no other host
reachable: headless Chromium loads the page, runs Swagger UI and shows every operation
and the Authorize button. Skips only where no Chromium is installed (.ci/run installs
Debian's)."""

import shutil
import subprocess
from pathlib import Path

import pytest

from sim_client.embedded import embedded_server

pytestmark = pytest.mark.slow  # a server and a browser

BROWSER = next(
    (
        found
        for name in ("chromium", "chromium-browser", "google-chrome")
        if (found := shutil.which(name))
    ),
    None,
)


def headless(url: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            str(BROWSER),
            "--headless",
            "--no-sandbox",  # CI runs as root
            "--disable-gpu",
            "--disable-dev-shm-usage",
            # every host but this one unreachable: the page must need nothing from outside
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
            "--virtual-time-budget=15000",
            *extra,
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.skipif(BROWSER is None, reason="no Chromium installed")
def test_swagger_ui_renders_offline_with_the_authorize_button(tmp_path: Path) -> None:
    with embedded_server() as server:
        done = headless(f"{server.url}/docs", "--dump-dom")
        shot = headless(
            f"{server.url}/docs", f"--screenshot={tmp_path / 'docs.png'}", "--window-size=1280,1400"
        )
        redoc = headless(f"{server.url}/redoc", "--dump-dom")
    dom = done.stdout
    assert done.returncode == 0, done.stderr[-2000:]
    assert 'class="swagger-ui"' in dom
    assert "btn authorize" in dom  # the bearer scheme's Authorize button
    for operation in ("report_state", "run_tick", "register_vehicle", "verify_ledger"):
        assert operation in dom, operation
    assert shot.returncode == 0 and (tmp_path / "docs.png").stat().st_size > 10_000
    assert redoc.returncode == 0 and "redoc" in redoc.stdout.lower()
    assert "/v1/maneuvers/{maneuver_id}/ticks" in redoc.stdout
