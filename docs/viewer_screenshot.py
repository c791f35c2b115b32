"""Make docs/viewer.png, the README's picture of ``codgs-warp view``: the demo in a headless Chromium, paused on
P-frame 6, once with the overlays (lifted motion vectors, voxel motion field, the motion-vector panel) and once side
by side with the held-out reference and the timing panel.

    python docs/viewer_screenshot.py [--out docs/viewer.png]

Needs the ``view`` extra and Debian's ``chromium``; uses the tests' DevTools driver (``tests/browser.py``).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "viewer.png"))
    args = ap.parse_args()
    from browser import Browser
    from PIL import Image
    from test_viewer import _control, _settled

    proc = subprocess.Popen(
        [sys.executable, "-m", "codgs_warp", "view", "--demo", "--paused", "--port", "0", "--max-size", "1280"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        url = None
        for line in proc.stdout:
            m = re.search(r"(http://127\.0\.0\.1:\d+)", line)
            if m:
                url = m.group(1)
                break
        if url is None:
            raise SystemExit("the viewer did not start")
        shots = []
        with Browser(width=1280, height=720, timeout=120) as b:
            b.goto(url)
            b.wait_for("document.body.innerText.includes('frame 0 of 0')", 120)
            close = b.element_centre(
                "[...document.querySelectorAll('button')].find(b => b.closest('.mantine-Notification-root'))"
            )
            if close:  # the "software WebGL" notice of a GPU-less browser
                b.click(*close)
            for k in range(1, 7):  # one click per frame: the page coalesces clicks that come too fast
                b.click_button("Step forward")
                b.wait_for(f"document.body.innerText.includes('frame {k} of 0')", 120)
            for _ in range(2):  # back out a little from the held-out camera, to see it and its neighbours
                b.call("Input.dispatchMouseEvent", type="mouseWheel", x=450, y=380, deltaX=0, deltaY=120)
                time.sleep(0.1)
            for lab in ("Lifted MVs", "Voxel motion field", "Motion vectors"):
                b.click(*b.element_centre(_control(lab)))
            b.element_centre(_control("MV camera"))
            b.wait_for(
                "document.body.innerText.includes('valid of') && [...document.querySelectorAll('img')].some(i => "
                "i.naturalWidth > 100)",
                180,
            )
            shots.append(_settled(b, timeout=180, pause=2.0))
            for lab in ("Lifted MVs", "Voxel motion field", "Motion vectors"):
                b.click(*b.element_centre(_control(lab)))
            b.choose(_control("Show"), "stream | reference")
            b.element_centre("[...document.querySelectorAll('td')].find(t => t.textContent.trim() === 'end to end')")
            shots.append(_settled(b, timeout=180, pause=2.0))
    finally:
        proc.terminate()
        proc.wait(30)
    w, h = 800, 450
    out = Image.new("RGB", (w, 2 * h + 6), (255, 255, 255))
    for k, s in enumerate(shots):
        out.paste(Image.fromarray(s).resize((w, h), Image.LANCZOS), (0, k * (h + 6)))
    out.quantize(colors=256, dither=Image.Dither.NONE).save(args.out, optimize=True)
    print(f"wrote {args.out} ({os.path.getsize(args.out) // 1024} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
