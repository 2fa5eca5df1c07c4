//! Contract of the GPU side of the command line: `adapters` lists what wgpu sees; `run
//! --backend gpu` writes the same outputs as `--backend cpu` (to f32 accuracy); a missing
//! adapter is one clear line and exit code 2 under `--backend gpu`, and a note and the CPU path
//! under `--backend auto`; `check` passes; `bench` writes `bench.json` with every field.
//!
//! Tests that need an adapter say why and pass without one, unless `DISTCBF_REQUIRE_GPU=1`.

mod common;
use common::bin;

fn have_gpu() -> bool {
    common::gpu_or_skip(distcbf::gpu::GpuContext::new(None)).is_some()
}

/// The standard output of a command that must have succeeded (its output shown if not).
fn succeeded(o: &std::process::Output) -> String {
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn metrics(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("metrics.json")).unwrap()).unwrap()
}

#[test]
fn a_missing_adapter_is_an_error_for_gpu_and_a_fallback_for_auto() {
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .args([
            "run",
            "--backend",
            "gpu",
            "--adapter",
            "no-such-adapter",
            "--set",
            "sim.horizon=1",
            "--out",
        ])
        .arg(d.path().join("g"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("no adapter matches `no-such-adapter`"),
        "{err}"
    );
    assert!(!d.path().join("g").exists());

    let o = bin()
        .args([
            "run",
            "--backend",
            "auto",
            "--adapter",
            "no-such-adapter",
            "--set",
            "sim.horizon=1",
            "--out",
        ])
        .arg(d.path().join("a"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("running on the CPU path"));
    // A single run on the CPU takes the reference path, and says so.
    assert_eq!(metrics(&d.path().join("a"))["backend"], "reference");

    let o = bin()
        .args(["run", "--backend", "gpu", "--controller", "centralized"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("distributed controller"));
}

#[test]
fn gpu_run_writes_what_the_cpu_run_writes() {
    if !have_gpu() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    for b in ["gpu", "cpu"] {
        let o = bin()
            .args([
                "run",
                "--backend",
                b,
                "--set",
                "sim.horizon=30",
                "--record-every",
                "50",
                "--out",
            ])
            .arg(d.path().join(b))
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{b}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let (g, c) = (
        metrics(&d.path().join("gpu")),
        metrics(&d.path().join("cpu")),
    );
    assert_eq!(g["backend"], "gpu");
    assert!(g["adapter"].is_string());
    // The paper run's λ2 is simple throughout: neither spectrum flags a repeat.
    assert_eq!(g["lambda2_repeated_gpu"], 0);
    assert_eq!(c["lambda2_repeated_gpu"], serde_json::Value::Null);
    assert_eq!(g["lambda2_repeated"], 0);
    // f32 kernels: the runs agree to ~1e-8 in position over 600 steps (see distcbf::check).
    for k in [
        "min_pair_distance",
        "min_obstacle_clearance",
        "min_lambda2_binary",
        "min_lambda2_weighted",
    ] {
        let (a, b) = (g[k].as_f64().unwrap(), c[k].as_f64().unwrap());
        assert!((a - b).abs() < 1e-6, "{k}: gpu {a} cpu {b}");
    }
    for k in [
        "edge_events",
        "clf_relaxed",
        "safety_relaxed",
        "qp_failed",
        "safe",
        "connected",
        "reached",
        "steps",
    ] {
        assert_eq!(g[k], c[k], "{k}");
    }
    let read = |b: &str, f: &str| std::fs::read_to_string(d.path().join(b).join(f)).unwrap();
    assert_eq!(read("gpu", "edges.csv"), read("cpu", "edges.csv"));
    let (tg, tc) = (read("gpu", "trajectory.csv"), read("cpu", "trajectory.csv"));
    assert_eq!(tg.lines().count(), tc.lines().count());
    for (lg, lc) in tg.lines().zip(tc.lines()).skip(1) {
        let fg: Vec<&str> = lg.split(',').collect();
        let fc: Vec<&str> = lc.split(',').collect();
        assert_eq!(fg[..2], fc[..2]);
        for k in 2..4 {
            let (a, b): (f64, f64) = (fg[k].parse().unwrap(), fc[k].parse().unwrap());
            assert!((a - b).abs() < 1e-6, "{lg} vs {lc}");
        }
    }
}

#[test]
fn adapters_check_and_bench_run() {
    let o = bin().arg("adapters").output().unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).contains("index"));
    if !have_gpu() {
        return;
    }
    let o = bin()
        .args(["check", "--states", "6", "--steps", "30"])
        .output()
        .unwrap();
    let out = succeeded(&o);
    for q in [
        "h_ij",
        "lambda2",
        "dlambda2/dx_i",
        "rows Psi",
        "fast y (30 substeps, agent)",
        "fast y (30 substeps, scenario)",
        "local controls",
        "positions (30 plant steps, --qp clarabel)",
        "positions (30 plant steps, QPs and plant on the gpu, df32)",
        "qp_exact (gpu, f32) vs the exact solver (cpu, f64)",
        "rows broken / c, solved as stated",
    ] {
        assert!(out.contains(q), "check table lacks {q}");
    }
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .args(["bench", "--batch", "1,3", "--steps", "2", "--out"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("bench.json")).unwrap()).unwrap();
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), 6, "reference, cpu and gpu for B = 1 and 3");
    let backends: Vec<&str> = results
        .iter()
        .map(|r| r["backend"].as_str().unwrap())
        .collect();
    assert_eq!(
        backends,
        ["reference", "cpu", "gpu", "reference", "cpu", "gpu"]
    );
    for r in results {
        assert_eq!(r["qp"], "clarabel");
        // The GPU rows name their layout, the one chosen for five agents; the CPU rows none.
        let layout = if r["backend"] == "gpu" {
            serde_json::json!("scenario")
        } else {
            serde_json::Value::Null
        };
        assert_eq!(r["layout"], layout);
        for k in [
            "backend",
            "adapter",
            "B",
            "N",
            "steps",
            "wall_seconds",
            "scenario_steps_per_s",
            "seconds",
        ] {
            assert!(r.get(k).is_some(), "bench result lacks {k}");
        }
        for k in ["terms", "fast", "readback", "qp", "upload", "other"] {
            assert!(r["seconds"][k].as_f64().unwrap() >= 0.0);
        }
        let wall = r["sequential_wall_seconds"].as_f64().unwrap();
        let sum: f64 = ["terms", "fast", "readback", "qp", "upload", "other"]
            .iter()
            .map(|k| r["seconds"][k].as_f64().unwrap())
            .sum();
        assert!(sum <= wall * 1.05 + 1e-3, "phases {sum} exceed wall {wall}");
        assert_eq!(r["N"], 5);
        assert!(r["scenario_steps_per_s"].as_f64().unwrap() > 0.0);
        // The counted operations of the paper's fast phase at its rate: 250 substeps of 1 620 in
        // the dense layouts; the reference path runs the neighbour-sparse model, counted at the
        // start's pairs (5 agents, 13 own rows each).
        let per_substep = if r["backend"] == "reference" {
            let s = distcbf::Scenario::paper();
            let model = distcbf::model::Model::new(&s);
            let x = distcbf::model::positions(&s);
            let slots = 2 * distcbf::model::terms::Terms::evaluate(&model, &x)
                .pairs
                .len();
            distcbf::bench::neighbour_cost(5, 13, slots).0
        } else {
            1620.0
        };
        let gflops = r["fast_gflop_per_s"].as_f64().unwrap();
        let rate = r["fast_scenario_steps_per_s"].as_f64().unwrap();
        assert!((gflops - 250.0 * per_substep * rate / 1e9).abs() <= 1e-9 * gflops.max(1.0));
    }
    let limits = &v["device_limits"];
    assert!(limits["max_storage_buffer_binding_size"].as_u64().unwrap() > 0);
    assert!(limits["f64"].is_boolean());
}

#[test]
fn a_batch_on_the_gpu_matches_the_cpu_batch() {
    if !have_gpu() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    for b in ["gpu", "cpu"] {
        let o = bin()
            .args([
                "batch",
                "--backend",
                b,
                "--runs",
                "5",
                "--seed",
                "2",
                "--set",
                "sim.horizon=5",
                "--out",
            ])
            .arg(d.path().join(b))
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{b}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let rows = |b: &str| -> Vec<Vec<String>> {
        let mut r = csv::Reader::from_path(d.path().join(b).join("runs.csv")).unwrap();
        r.records()
            .map(|x| x.unwrap().iter().map(String::from).collect())
            .collect()
    };
    let (g, c) = (rows("gpu"), rows("cpu"));
    assert_eq!(g.len(), 5);
    for (rg, rc) in g.iter().zip(&c) {
        // index, seed, redraws and the start positions are drawn on the CPU: identical.
        assert_eq!(rg[..13], rc[..13]);
        // min_pair_distance agrees to f32 accuracy; the flags agree exactly.
        let (a, b): (f64, f64) = (rg[13].parse().unwrap(), rc[13].parse().unwrap());
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        assert_eq!(
            rg[rg.len() - 4..rg.len() - 1],
            rc[rc.len() - 4..rc.len() - 1]
        );
    }
}

/// On the GPU a scenario whose fast variables diverge is masked out of its lockstep batch: it
/// gets status `diverged`, the others go on, and the statuses equal the CPU batch's.
#[test]
fn a_diverging_scenario_is_masked_out_of_the_gpu_batch() {
    if !have_gpu() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let mut status = Vec::new();
    for b in ["gpu", "cpu"] {
        let dir = d.path().join(b);
        let o = bin()
            .args(["batch", "--backend", b, "--runs", "8", "--chunk", "4"])
            .args(["--set", "sim.horizon=5", "--set", "sim.eta=0.8", "--out"])
            .arg(&dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let runs = std::fs::read_to_string(dir.join("runs.csv")).unwrap();
        let mut rdr = csv::Reader::from_reader(runs.as_bytes());
        let col = rdr
            .headers()
            .unwrap()
            .iter()
            .position(|h| h == "status")
            .unwrap();
        status.push(
            rdr.records()
                .map(|r| r.unwrap()[col].to_string())
                .collect::<Vec<_>>(),
        );
    }
    assert!(status[0].iter().any(|s| s == "diverged") && status[0].iter().any(|s| s == "ok"));
    assert_eq!(status[0], status[1]);
}

/// `bench --scaling --gpu-lambda2` times each step's weighted λ2 with L·X on the device against
/// the CPU's on the same Laplacians: the same LOBPCG in f64, so the two λ2 agree to the solver's
/// tolerance (1e-9, its test against the dense decomposition), and every solve made device
/// products. Without --scaling the flag is refused.
#[test]
fn bench_times_the_sparse_lambda2_with_products_on_the_device() {
    if !have_gpu() {
        return;
    }
    let ctx = distcbf::gpu::GpuContext::new(None).unwrap();
    if !ctx.adapter.f64 {
        eprintln!("skipping: {} has no SHADER_F64", ctx.adapter.name);
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .args([
            "bench",
            "--scaling",
            "30",
            "--steps",
            "2",
            "--gpu-lambda2",
            "--out",
        ])
        .arg(d.path())
        .output()
        .unwrap();
    let out = succeeded(&o);
    assert!(out.contains("L·X on the CPU and on"), "{out}");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("bench.json")).unwrap()).unwrap();
    let l = &v["scaling"][0]["lambda2"];
    assert!(l["cpu_seconds"].as_f64().unwrap() > 0.0, "{l}");
    assert!(l["device_seconds"].as_f64().unwrap() > 0.0, "{l}");
    assert!(
        l["device_products_per_solve"].as_f64().unwrap() >= 1.0,
        "{l}"
    );
    assert!(l["max_lambda2_difference"].as_f64().unwrap() <= 1e-9, "{l}");

    let o = bin().args(["bench", "--gpu-lambda2"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--scaling"));
}

/// A `goal` scenario runs on the GPU: `run --backend gpu` on the device (its metrics say so and
/// its trajectory carries the nominal control), `auto` on the CPU where the only adapter is a
/// software one, and `bench` times its GPU rows beside the CPU's.
#[test]
fn goal_runs_take_the_gpu() {
    let d = tempfile::tempdir().unwrap();
    let run = |name: &str, backend: &[&str]| {
        bin()
            .args(["run", "--scenario", "swap:4", "--set", "sim.horizon=1"])
            .args(backend)
            .arg("--out")
            .arg(d.path().join(name))
            .output()
            .unwrap()
    };
    succeeded(&run("a", &[]));
    let auto = metrics(&d.path().join("a"))["backend"].clone();
    if !have_gpu() {
        assert_eq!(auto, "reference");
        return;
    }
    succeeded(&run("g", &["--backend", "gpu"]));
    let m = metrics(&d.path().join("g"));
    assert_eq!(m["backend"], "gpu");
    assert_eq!(m["safe"], true);
    let traj = std::fs::read_to_string(d.path().join("g/trajectory.csv")).unwrap();
    assert!(
        traj.starts_with("t,agent,x,y,ux,uy,V,ux_nom,uy_nom\n"),
        "{traj:.80}"
    );
    let o = bin()
        .args([
            "bench",
            "--scenario",
            "swap:4",
            "--batch",
            "2",
            "--steps",
            "2",
            "--out",
        ])
        .arg(d.path().join("b"))
        .output()
        .unwrap();
    succeeded(&o);
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("b/bench.json")).unwrap()).unwrap();
    let backends: Vec<&str> = v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["backend"].as_str().unwrap())
        .collect();
    assert_eq!(backends, ["reference", "cpu", "gpu"]);
}
