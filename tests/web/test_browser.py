"""End to end in headless Chromium (Debian's chromium + chromium-driver, driven by selenium): load the
page, plan a benchmark scene, see the candidates on the camera frame and in the BEV plot, simulate the
selected candidate, watch its progress and the video play. A screenshot is checked for the plot and
the video. Skips without Chromium unless WORLDDRIVE_REQUIRE_BROWSER=1 (CI sets it)."""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
REQUIRED = os.environ.get("WORLDDRIVE_REQUIRE_BROWSER") == "1"
SCREENSHOT_DIR = Path(os.environ.get("WORLDDRIVE_SCREENSHOT_DIR", "runs/browser-test"))

try:
    import selenium  # noqa: F401

    SELENIUM = True
except ImportError:
    SELENIUM = False

if not (CHROMIUM and CHROMEDRIVER and SELENIUM):
    missing = "chromium" if not CHROMIUM else "chromedriver" if not CHROMEDRIVER else "selenium"
    if REQUIRED:
        raise RuntimeError(f"WORLDDRIVE_REQUIRE_BROWSER=1 but {missing} is missing (run `make browser`)")
    pytest.skip(f"{missing} is not installed (`make browser` installs it)", allow_module_level=True)

from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402


@pytest.fixture(scope="module")
def browser():
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1400,1100",
        "--autoplay-policy=no-user-gesture-required",
    ):
        options.add_argument(argument)  # fmt: skip
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def element_is_shown(driver, element_id: str) -> bool:
    """Visible, of a real size and wholly inside the window (so it is in the screenshot)."""
    return bool(
        driver.execute_script(
            "const e = document.getElementById(arguments[0]); const r = e.getBoundingClientRect();"
            "return !e.hidden && r.width > 50 && r.height > 50 && r.top >= 0 && r.left >= 0"
            " && r.bottom <= window.innerHeight && r.right <= window.innerWidth"
            " && getComputedStyle(e).visibility !== 'hidden';",
            element_id,
        )
    )


def crop(screenshot: Image.Image, driver, element_id: str) -> np.ndarray:
    """The pixels of an element in a full-window screenshot (device pixels)."""
    box = driver.execute_script(
        "const r = document.getElementById(arguments[0]).getBoundingClientRect();"
        "return [r.left, r.top, r.right, r.bottom, window.devicePixelRatio];",
        element_id,
    )
    left, top, right, bottom, ratio = box
    return np.asarray(
        screenshot.crop(tuple(round(v * ratio) for v in (left, top, right, bottom))).convert("RGB")
    )


def test_plan_a_scene_and_watch_a_simulated_future(base_url: str, browser) -> None:
    wait = WebDriverWait(browser, 90, poll_frequency=0.2)
    browser.get(base_url + "/")
    assert "WorldDrive" in browser.title
    wait.until(lambda d: "loaded" in d.find_element(By.ID, "plan-status").text)
    scenes = Select(browser.find_element(By.ID, "scene-select"))
    assert len(scenes.options) >= 4
    scenes.select_by_index(1)
    wait.until(lambda d: "test-0000001" in d.find_element(By.ID, "plan-status").text)
    assert browser.find_element(By.ID, "vx").get_attribute("value") not in ("", "8")  # the scene's speed
    assert len(browser.find_elements(By.CSS_SELECTOR, "#frame-strip img")) == 4

    browser.find_element(By.ID, "plan-button").click()
    wait.until(lambda d: d.execute_script(
        "const b = document.getElementById('bev-image'), c = document.getElementById('camera-image');"
        "return b.complete && b.naturalWidth > 0 && c.complete && c.naturalWidth > 0;"
    ))  # fmt: skip
    rows = browser.find_elements(By.CSS_SELECTOR, "#candidates tbody tr")
    assert len(rows) == 5
    assert len(browser.find_elements(By.CSS_SELECTOR, "#candidates tbody tr.selected")) == 1
    assert "planned: 5 candidates" in browser.find_element(By.ID, "plan-status").text

    browser.find_element(By.ID, "steps").send_keys("3")
    browser.find_element(By.CSS_SELECTOR, "#candidates tbody tr.selected .simulate-button").click()
    seen_progress = set()

    def video_playing(driver) -> bool:
        seen_progress.add(driver.find_element(By.ID, "sim-status").text.split(":")[-1].strip()[:30])
        return driver.execute_script(
            "const v = document.getElementById('video');"
            "return !v.hidden && v.readyState >= 2 && v.videoWidth > 0 && v.duration > 0;"
        )

    wait.until(video_playing)
    status = browser.find_element(By.ID, "sim-status").text
    assert "simulated future, 9 frames" in status, status
    assert any("queued" in text or "denoising step" in text for text in seen_progress), seen_progress
    assert float(browser.find_element(By.ID, "sim-progress").get_attribute("value")) == 1.0
    assert browser.execute_script("return document.getElementById('video').videoWidth") >= 128

    browser.execute_script("window.scrollTo(0, 0)")
    png = browser.get_screenshot_as_png()
    SCREENSHOT_DIR.mkdir(parents=True, exist_ok=True)
    (SCREENSHOT_DIR / "page.png").write_bytes(png)  # kept for a person to look at
    assert element_is_shown(browser, "bev-image") and element_is_shown(browser, "video")
    assert element_is_shown(browser, "camera-image")
    screenshot = Image.open(io.BytesIO(png))
    bev = crop(screenshot, browser, "bev-image")
    assert bev.std() > 20  # a drawn plot, not a blank box
    green = (bev[..., 1] > 150) & (bev[..., 0] < 120) & (bev[..., 2] < 100)  # the selected candidate
    assert green.sum() > 50
    video = crop(screenshot, browser, "video")
    assert video.size and video.std() > 5  # a decoded frame is on screen, not an empty black box


def test_the_page_reports_api_errors(base_url: str, browser) -> None:
    browser.get(base_url + "/")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda d: "loaded" in d.find_element(By.ID, "plan-status").text)
    speed = browser.find_element(By.ID, "vx")
    speed.clear()
    speed.send_keys("500")  # unphysical: the API answers 422 naming the field
    browser.find_element(By.ID, "plan-button").click()
    wait.until(lambda d: "plan failed" in d.find_element(By.ID, "plan-status").text)
    text = browser.find_element(By.ID, "plan-status").text
    assert "422" in text and "ego_status.velocity" in text, text


def test_upload_four_frames_and_plan(base_url: str, browser, tmp_path) -> None:
    """The upload path: four files chosen (sorted by name, oldest first), the typed ego status, a plan
    drawn on the uploaded current frame and in the BEV plot."""
    paths = []
    for index in range(4):
        path = tmp_path / f"frame{index}.jpg"
        pixels = np.full((180, 320, 3), (90 + 10 * index, 110, 130), np.uint8)
        pixels[90:] = (70, 70, 70)  # a "road" below the horizon
        Image.fromarray(pixels).save(path, "JPEG")
        paths.append(str(path))
    browser.get(base_url + "/")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda d: "loaded" in d.find_element(By.ID, "plan-status").text)
    browser.find_element(By.ID, "frame-files").send_keys("\n".join(reversed(paths)))
    wait.until(lambda d: "4 uploaded frames" in d.find_element(By.ID, "plan-status").text)
    assert browser.execute_script("return document.querySelector('input[value=upload]').checked")
    for field, value in (("vx", "5"), ("k", "3")):
        element = browser.find_element(By.ID, field)
        element.clear()
        element.send_keys(value)
    Select(browser.find_element(By.ID, "command")).select_by_visible_text("left")
    browser.find_element(By.ID, "plan-button").click()
    wait.until(lambda d: "planned: 3 candidates" in d.find_element(By.ID, "plan-status").text)
    wait.until(lambda d: d.execute_script(
        "const b = document.getElementById('bev-image'), c = document.getElementById('camera-image');"
        "return b.complete && b.naturalWidth > 0 && c.complete && c.naturalWidth >= 512;"
    ))  # fmt: skip
    assert len(browser.find_elements(By.CSS_SELECTOR, "#candidates tbody tr")) == 3
