"""ORB-SLAM3 (monocular) as expo's judge: tracks one folder of frames, writes what it saw.

Run by `expo eval --judge orbslam3` (and `expo eval table`) as a separate process, one run per
process, so that ORB-SLAM3 (GPL-3.0, through PyPI's pyorbslam3) is never linked into expo and a
crash costs one run, not the table. Reads FRAMES/rgb.txt (TUM's layout: `timestamp path` a
line, `#` comments; 8-bit grey images), feeds every frame to `Slam.track_monocular` with the
sequence's own timestamp, and writes OUT (JSON): per frame the tracking state, whether the pose
is valid, the camera-to-world pose (row-major 4x4) and the number of tracked points; the time to
load the vocabulary and to track.

Pacing: ORB-SLAM3's monocular tracker inserts no keyframe while its local mapper is busy, so the
rate at which frames arrive changes what it tracks. Frame i is handed over no earlier than
i * PERIOD_MS after the first (a camera's frame rate in wall-clock time; 0: as fast as
tracking goes). Timestamps stay the sequence's own: ORB-SLAM3's "recently lost" timeout and
keyframe spacing follow them, not the wall clock.
"""

import argparse
import json
import os
import sys
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", required=True)
    ap.add_argument("--vocab", required=True)
    ap.add_argument("--settings", required=True)
    ap.add_argument("--period-ms", type=float, default=0.0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    import numpy as np
    from PIL import Image
    import pyorbslam3 as orb

    listing = os.path.join(a.frames, "rgb.txt")
    frames = []
    with open(listing) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 2:
                sys.exit(f"{listing}:{n}: expected `timestamp path`, got {line!r}")
            try:
                t = float(parts[0])
            except ValueError:
                sys.exit(f"{listing}:{n}: timestamp {parts[0]!r} is not a number")
            frames.append((t, os.path.join(a.frames, parts[1])))
    if not frames:
        sys.exit(f"{listing}: no frames")
    images = []
    for t, path in frames:
        img = np.asarray(Image.open(path))
        if img.dtype != np.uint8 or img.ndim != 2:
            sys.exit(f"{path}: expected an 8-bit grey image, got {img.dtype} with shape {img.shape}")
        images.append(np.ascontiguousarray(img))

    t0 = time.monotonic()
    slam = orb.Slam(a.vocab, a.settings, sensor=orb.Sensor.MONOCULAR, use_viewer=False)
    load_s = time.monotonic() - t0
    out = []
    start = time.monotonic()
    for i, ((t, _), img) in enumerate(zip(frames, images)):
        if a.period_ms > 0:
            wait = start + i * a.period_ms / 1e3 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        r = slam.track_monocular(img, t)
        pose = None
        if r.pose_valid:
            pose = [float(v) for v in np.asarray(r.pose_wc, dtype=np.float64).reshape(-1)]
        out.append({
            "t": t,
            "state": str(r.state).split(".")[-1],
            "pose_valid": bool(r.pose_valid),
            "pose_wc": pose,
            "points": int(r.num_tracked_points),
        })
    track_s = time.monotonic() - start
    slam.shutdown()
    tmp = a.out + ".part"
    with open(tmp, "w") as f:
        json.dump({"frames": out, "load_s": load_s, "track_s": track_s, "period_ms": a.period_ms}, f)
    os.replace(tmp, a.out)
    # ORB-SLAM3's threads can outlive shutdown(); leave without waiting for them.
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
