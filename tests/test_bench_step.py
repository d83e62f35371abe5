"""`python -m epc.bench step`: structure of its report on a tiny configuration (speed itself is
measured by running the benchmark, not asserted here)."""
import json
import subprocess
import sys

from epc import profiling


def test_step_benchmark_splits_every_stage_by_part():
    r, r_bf16 = profiling.bench_one(64, 128, ["fp32", "bf16"], list(profiling.STAGES), repeats=1, width_multiplier=0.125,
                                threads=None)
    assert r["size"] == "64x128" and r["batch"] == 4 and r["peak_rss_mb"] > 0
    assert (r["precision"], r_bf16["precision"]) == ("fp32", "bf16") and set(r_bf16["stages"]) == set(profiling.STAGES)
    for key, stage in r["stages"].items():
        parts = stage["parts"]
        assert stage["step"] > 0 and parts["optimizer"] > 0 and parts["losses.forward"] > 0
        assert parts["losses.backward"] > 0
        trains_depth = key in ("1", "3a")
        expected = {"depth_net.forward", "motion_net.forward", "depth_net.backward", "motion_net.backward"} \
            if trains_depth else {"flow_net.forward", "flow_net.backward"}
        assert expected <= set(parts), (key, sorted(parts))
        # Every stage runs operators: rigid flow + warp in depth stages, cost volume + warp in PWC-Net.
        ops = {k.split(".")[1] for k in parts if k.startswith("op.")}
        assert ("rigid_flow" in ops) if trains_depth else ("cost_volume" in ops), (key, ops)
        assert 0 < stage["operators_share"] < 1
    assert "losses.hmp" in r["stages"]["3a"]["parts"]


def test_step_benchmark_cli_writes_json(tmp_path):
    out = tmp_path / "r.json"
    subprocess.run([sys.executable, "-m", "epc.bench", "step", "--sizes", "64x128", "--precisions", "fp32",
                    "--stages", "2", "--repeats", "1", "--width", "0.125", "--json", str(out)], check=True,
                   capture_output=True, text=True)
    (result,) = json.loads(out.read_text())
    assert result["stages"]["2"]["step"] > 0


def test_step_benchmark_rejects_bad_sizes():
    p = subprocess.run([sys.executable, "-m", "epc.bench", "step", "--sizes", "100x204"], capture_output=True,
                       text=True)
    assert p.returncode == 2 and "multiples of 8" in p.stderr
