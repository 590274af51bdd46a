"""``avsi-eval video`` and ``avsi-bench sim`` end to end, on the fastest cell (no dilation, 8 mm)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

cv2 = pytest.importorskip("cv2")


def test_video_writes_a_readable_mp4_and_a_still(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from eval import video

    out, still = tmp_path / "tmp" / "x.mp4", tmp_path / "tmp" / "x.png"  # tmp/ does not exist yet
    rc = video.main(["--experiment", "no_dilation", "--shunt-od-mm", "8", "--width", "160", "--height", "100",
                     "--out", str(out), "--still", str(still), "--no-progress"])  # fmt: skip
    assert rc == 0
    assert out.stat().st_size > 0
    cap = cv2.VideoCapture(str(out))
    try:
        assert cap.isOpened()
        frames = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            assert frame.shape == (100, 160, 3)
            frames += 1
    finally:
        cap.release()
    assert frames > 10
    image = cv2.imread(str(still))
    assert image is not None and image.shape == (100, 160, 3)
    summary = capsys.readouterr().out
    assert f"frames={frames}" in summary and str(out) in summary


def test_video_rejects_other_extensions(capsys: pytest.CaptureFixture[str]) -> None:
    from eval import video

    with pytest.raises(SystemExit):
        video.main(["--out", "x.avi"])
    assert ".mp4" in capsys.readouterr().err


def test_bench_sim_json(capsys: pytest.CaptureFixture[str]) -> None:
    from eval import bench

    assert bench.main(["sim", "--json", "--trials", "1", "--cells", "no_dilation/0deg/8mm"]) == 0
    report = json.loads(capsys.readouterr().out)
    cell = report["cells"]["no_dilation/0deg/8mm"]
    assert cell["median_real_time_factor"] > 0
    assert report["median_real_time_factor"]["no_dilation/0deg/8mm"] == cell["median_real_time_factor"]
    assert cell["trials"] == 1 and cell["median_control_steps_per_s"] > 0
    assert report["required"] == {"cell": "dilation_screw/0deg/14mm", "real_time_factor_min": 3.0, "aim": 10.0}
    assert report["meets_required"] is None  # the required cell was not run
    assert report["machine"]["cpu_count"] >= 1


def test_bench_perception_times_the_pipeline_and_both_arms_offsets(capsys: pytest.CaptureFixture[str]) -> None:
    from eval import bench

    assert bench.main(["perception", "--json", "--frames", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 2 and report["rim_found"] == 2
    assert set(report["median_ms"]) == {"render", "segmentation", "deprojection", "ransac", "total", "tool_offset", "jaw_offset"}
    assert all(ms > 0 for ms in report["median_ms"].values())
    assert report["tool_offset_max_error_mm"] < 0.05  # the simulator's camera: near exact (README)
    assert report["jaw_offset_max_error_mm"] < 0.1
    assert bench.main(["perception", "--frames", "1"]) == 0
    out = capsys.readouterr().out
    assert "tool offset" in out and "jaw offset" in out
