"""Writes tests/data/colmap_reference/{bin,txt}: a small COLMAP model written by pycolmap (COLMAP's own writer),
which tests/test_colmap.py reads with codgs_warp's reader. Run once by hand (pip install pycolmap); the
values are those of MODEL below, which the test repeats."""

import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))

CAMERAS = {  # camera_id: (model, width, height, params)
    1: ("SIMPLE_PINHOLE", 160, 96, [118.0, 80.0, 48.0]),
    2: ("PINHOLE", 160, 96, [118.0, 119.5, 81.0, 47.0]),
    3: ("SIMPLE_RADIAL", 160, 96, [118.0, 80.0, 48.0, -0.05]),
    4: ("OPENCV", 160, 96, [118.0, 119.0, 80.5, 48.5, -0.04, 0.01, 0.001, -0.002]),
    5: ("FULL_OPENCV", 160, 96, [118.0, 119.0, 80.5, 48.5, -0.04, 0.01, 0.001, -0.002, 0.001, 0.0, 0.0, 0.0]),
}


def images():
    rng = np.random.default_rng(7)
    out = {}
    for iid in CAMERAS:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        out[iid] = (q, rng.normal(size=3), iid, f"cam{iid:02d}.png")
    return out


def main():
    import pycolmap

    rec = pycolmap.Reconstruction()
    for cid, (model, w, h, params) in CAMERAS.items():
        rec.add_camera(pycolmap.Camera(camera_id=cid, model=model, width=w, height=h, params=params))
    for iid, (q, t, cid, name) in images().items():
        rig = pycolmap.Rig(rig_id=iid)
        rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid))
        rec.add_rig(rig)
        im = pycolmap.Image(image_id=iid, name=name, camera_id=cid, keypoints=np.array([[10.0 + iid, 20.0]]))
        frame = pycolmap.Frame(frame_id=iid, rig_id=iid)
        frame.add_data_id(im.data_id)
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), t)
        rec.add_frame(frame)
        im.frame_id = iid
        rec.add_image(im)
        rec.register_frame(iid)
    track = pycolmap.Track()
    track.add_element(1, 0)
    track.add_element(2, 0)
    rec.add_point3D(np.array([0.1, 0.2, 3.0]), track, np.array([10, 20, 30], np.uint8))
    for form in ("bin", "txt"):
        d = os.path.join(HERE, "colmap_reference", form)
        os.makedirs(d, exist_ok=True)
        (rec.write_binary if form == "bin" else rec.write_text)(d)
    print(rec.summary(), file=sys.stderr)


if __name__ == "__main__":
    main()
