//! `junction-baselines sweep` end to end through the command line: every file and figure, resume,
//! cells run as separate processes and merged, through a server the sweep starts, bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_junction-baselines"))
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("junction-sweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A tiny sweep: 2 densities × (baselines, then Net B and Net M z = −5 for 2 training seeds),
/// a few trials each.
const SPEC: [&str; 12] = [
    "--densities",
    "0.1,0.2",
    "--z",
    "-5",
    "--margins",
    "0,4",
    "--episodes",
    "40",
    "--eval-episodes",
    "12",
    "--seeds",
    "3,4",
];
const CELLS: [&str; 10] = [
    "d0.1-baselines",
    "d0.1-net-b-s3",
    "d0.1-net-m-5-s3",
    "d0.1-net-b-s4",
    "d0.1-net-m-5-s4",
    "d0.2-baselines",
    "d0.2-net-b-s3",
    "d0.2-net-m-5-s3",
    "d0.2-net-b-s4",
    "d0.2-net-m-5-s4",
];
const FIGURES: [&str; 6] = [
    "a_training.png",
    "b_min_gap.png",
    "c_braking.png",
    "d_histograms.png",
    "e_margins.png",
    "f_density.png",
];

fn sweep(out: &Path, extra: &[&str]) -> Output {
    bin().arg("sweep").args(SPEC).arg("--out").arg(out).args(extra).output().unwrap()
}

fn ok(o: Output) -> Output {
    assert!(
        o.status.success(),
        "failed ({}):\nstdout: {}\nstderr: {}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn mtime(p: &Path) -> SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn png_size(p: &Path) -> (u32, u32) {
    junction_baselines::sweep::plots::png_size(p).unwrap()
}

#[test]
fn a_tiny_sweep_writes_every_file_and_figure_then_resumes() {
    let out = dir("tiny");
    let o = ok(sweep(&out, &["--jobs", "2", "--json"]));
    let written: serde_json::Value =
        serde_json::from_str(String::from_utf8(o.stdout).unwrap().lines().last().unwrap()).unwrap();
    assert_eq!(written["report"], out.join("report.md").to_str().unwrap());

    for id in CELLS {
        let c = out.join("cells").join(id);
        assert!(c.join("cell.json").is_file(), "{id}: no cell.json");
        if id.contains("net") {
            let log = read(&c.join("train/train.csv"));
            assert_eq!(log.lines().count(), 41, "{id}: one row per training trial");
            assert!(
                !c.join("train/replay.bin").exists(),
                "{id}: the replay is dropped once the cell is done"
            );
            let net = id[5..].rsplit_once("-s").unwrap().0;
            assert_eq!(read(&c.join(format!("eval-{net}.csv"))).lines().count(), 13);
        } else {
            for f in ["eval-random-m0.csv", "eval-go-when-safe-m0.csv", "eval-go-when-safe-m4.csv"] {
                assert_eq!(read(&c.join(f)).lines().count(), 13, "{id}/{f}");
            }
        }
    }
    // summary.csv: per density, random, go-when-safe per margin, then Net B and Net M per seed.
    let csv = read(&out.join("summary.csv"));
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    let policies: Vec<(&str, &str, &str, &str)> = rows.iter().map(|r| (r[0], r[1], r[2], r[3])).collect();
    let want: Vec<(&str, &str, &str, &str)> = ["0.1", "0.2"]
        .into_iter()
        .flat_map(|d| {
            [
                (d, "random", "0", ""),
                (d, "go-when-safe", "0", ""),
                (d, "go-when-safe", "4", ""),
                (d, "net-b", "0", "3"),
                (d, "net-m-5", "0", "3"),
                (d, "net-b", "0", "4"),
                (d, "net-m-5", "0", "4"),
            ]
        })
        .collect();
    assert_eq!(policies, want);
    for r in &rows {
        assert_eq!(r[4], "12", "12 evaluation trials per policy: {r:?}");
        assert_eq!(r[6], "0", "no collision inside the shield: {r:?}");
        if r[1].starts_with("net") {
            assert_eq!((r[17], r[18]), ("40", "0"), "40 training trials, no collision: {r:?}");
        }
    }
    let json: serde_json::Value = serde_json::from_str(&read(&out.join("summary.json"))).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 14);
    assert_eq!(json["spec"]["densities"], serde_json::json!([0.1, 0.2]));

    let report = read(&out.join("report.md"));
    for f in FIGURES {
        let (w, h) = png_size(&out.join("figures").join(f));
        assert!(w >= 400 && h >= 200, "{f}: {w}×{h}");
        assert!(report.contains(&format!("](figures/{f})")), "report.md shows {f}");
    }
    assert!(
        report.contains("**Collisions: 0 in 320 training trials, 0 in 168 evaluation trials.**"),
        "{report}"
    );
    assert!(report.contains("over 2 training seeds"), "{report}");
    assert!(report.contains("| net-b | 0 | 2 |"), "a net's row aggregates its 2 seeds: {report}");
    assert!(report.contains("| net-b − random m=0 | 12 |"), "paired by evaluation seed: {report}");

    // A rerun finds every cell finished and runs none.
    let before: Vec<SystemTime> =
        CELLS.iter().map(|id| mtime(&out.join("cells").join(id).join("cell.json"))).collect();
    let again = ok(sweep(&out, &["--jobs", "2"]));
    assert!(String::from_utf8_lossy(&again.stderr).contains("10 of 10 cells already finished"));
    let after: Vec<SystemTime> =
        CELLS.iter().map(|id| mtime(&out.join("cells").join(id).join("cell.json"))).collect();
    assert_eq!(before, after, "no finished cell ran again");
    assert_eq!(read(&out.join("summary.csv")), csv);

    // A lost cell is the only one that runs again, and comes out the same.
    std::fs::remove_file(out.join("cells/d0.2-net-b-s3/cell.json")).unwrap();
    let third = ok(sweep(&out, &["--jobs", "2"]));
    assert!(String::from_utf8_lossy(&third.stderr).contains("9 of 10 cells already finished"));
    let now: Vec<SystemTime> =
        CELLS.iter().map(|id| mtime(&out.join("cells").join(id).join("cell.json"))).collect();
    for (i, id) in CELLS.iter().enumerate() {
        assert_eq!(now[i] == before[i], *id != "d0.2-net-b-s3", "{id}");
    }
    assert_eq!(read(&out.join("summary.csv")), csv);

    // A changed evaluation size invalidates every cell's results (they depend on it).
    let mut spec: Vec<&str> = SPEC.to_vec();
    spec[9] = "6";
    let o = ok(bin().arg("sweep").args(&spec).arg("--out").arg(&out).output().unwrap());
    assert!(!String::from_utf8_lossy(&o.stderr).contains("already finished"));
    assert!(read(&out.join("summary.csv")).lines().skip(1).all(|l| l.split(',').nth(4) == Some("6")));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn cells_run_apart_and_merged_equal_one_run_through_the_server() {
    // One run, every episode through a `junction serve` the sweep starts and stops.
    let whole = dir("whole");
    let o = ok(sweep(&whole, &["--serve", "--jobs", "2"]));
    assert!(String::from_utf8_lossy(&o.stdout).contains("report in"));
    let cell: serde_json::Value =
        serde_json::from_str(&read(&whole.join("cells/d0.1-net-b-s3/cell.json"))).unwrap();
    assert!(cell["ran"].as_str().unwrap().starts_with("tcp://127.0.0.1:"), "{}", cell["ran"]);
    // The density's four nets trained as one population (the cells apart below train alone).
    assert_eq!(cell["trained_with"].as_array().map(Vec::len), Some(3), "{}", cell["trained_with"]);

    // The same sweep cell by cell, as a job array would run it: separate processes, in-process
    // episodes, two at a time, in reverse order; then the merge.
    let apart = dir("apart");
    let listed = ok(sweep(&apart, &["--list-cells", "--json"]));
    let cells: serde_json::Value = serde_json::from_slice(&listed.stdout).unwrap();
    let ids: Vec<&str> = cells.as_array().unwrap().iter().map(|c| c["id"].as_str().unwrap()).collect();
    assert_eq!(ids, CELLS);
    let early = bin().arg("sweep").args(SPEC).arg("--out").arg(&apart).arg("--merge").output().unwrap();
    assert!(!early.status.success());
    assert!(String::from_utf8_lossy(&early.stderr).contains("10 of 10 cells are not finished"));
    for pair in [[9, 8], [7, 6], [5, 4], [3, 2], [1, 0]] {
        let children: Vec<_> = pair
            .iter()
            .map(|i| {
                bin()
                    .arg("sweep")
                    .args(SPEC)
                    .arg("--out")
                    .arg(&apart)
                    .args(["--cell", &i.to_string(), "--quiet"])
                    .spawn()
                    .unwrap()
            })
            .collect();
        for mut c in children {
            assert!(c.wait().unwrap().success());
        }
    }
    ok(sweep(&apart, &["--merge"]));
    assert_eq!(read(&apart.join("summary.csv")), read(&whole.join("summary.csv")));
    // `report --from`: the same files rebuilt elsewhere from the folder alone.
    let rebuilt = dir("rebuilt");
    ok(bin().args(["report", "--from"]).arg(&apart).arg("--out").arg(&rebuilt).output().unwrap());
    for f in ["summary.csv", "report.md"] {
        assert_eq!(read(&rebuilt.join(f)), read(&apart.join(f)), "{f}");
    }
    let _ = std::fs::remove_dir_all(&rebuilt);
    for f in FIGURES {
        assert!(apart.join("figures").join(f).is_file());
    }
    let _ = std::fs::remove_dir_all(&whole);
    let _ = std::fs::remove_dir_all(&apart);
}

#[test]
fn bad_sweeps_are_refused_with_the_reason() {
    let out = dir("bad");
    let fails = |args: &[&str], says: &str| {
        let o = bin().arg("sweep").args(args).arg("--out").arg(&out).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} was accepted");
        assert!(err.contains(says), "{args:?}: '{says}' not in: {err}");
    };
    fails(&["--densities", "0", "--list-cells"], "densities: 0 is outside (0, 1]");
    fails(&["--z", "2", "--list-cells"], "z: 2 is not a timeout penalty");
    fails(&["--margins", "1,1", "--list-cells"], "margins: a value is given twice");
    fails(&["--eval-episodes", "0", "--list-cells"], "eval_episodes: must be ≥ 1");
    fails(&["--scenario", "no-such-scenario", "--list-cells"], "no-such-scenario");
    fails(&["--densities", "0.1", "--cell", "50"], "--cell 50: this sweep has 41 cells (0 to 40)");
    fails(&["--seeds", "1,1", "--list-cells"], "seeds: a value is given twice");
    fails(&["--population", "0", "--list-cells"], "population: must be ≥ 1");
    fails(&["--densities", "0.1", "--task", "9"], "--task 9: this sweep has 5 tasks (0 to 4)");
    fails(&["--task", "1", "--cell", "1"], "cannot be used with");
    fails(&["--densities", "x"], "invalid value 'x'");
    fails(&["--serve", "--via", "tcp://127.0.0.1:1"], "cannot be used with");
    std::fs::create_dir_all(&out).unwrap();
    let spec = out.join("s.toml");
    std::fs::write(&spec, "densities = [0.1]\nepisodez = 3\n").unwrap();
    fails(&["--spec", spec.to_str().unwrap(), "--list-cells"], "unknown key 'episodez'");
    std::fs::write(&spec, "densities = \"0.1\"\n").unwrap();
    fails(&["--spec", spec.to_str().unwrap(), "--list-cells"], "densities");
    std::fs::write(&spec, "densities = [0.1\n").unwrap();
    fails(&["--spec", spec.to_str().unwrap(), "--list-cells"], "not valid TOML");

    // A spec file and flags: the flags win.
    std::fs::write(&spec, "densities = [0.1, 0.3]\nz = [-1]\nbraking = false\nseeds = [7]\n").unwrap();
    let o = ok(bin()
        .args(["sweep", "--spec", spec.to_str().unwrap(), "--z", "-2,-3", "--list-cells", "--out"])
        .arg(&out)
        .output()
        .unwrap());
    let text = String::from_utf8(o.stdout).unwrap();
    let ids: Vec<&str> = text.lines().map(|l| l.split('\t').nth(1).unwrap()).collect();
    assert_eq!(
        ids,
        [
            "d0.1-baselines",
            "d0.1-net-m-2-s7",
            "d0.1-net-m-3-s7",
            "d0.3-baselines",
            "d0.3-net-m-2-s7",
            "d0.3-net-m-3-s7"
        ]
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// A sweep's population: the cells of one density train together in one process (`--task`), and
/// each net's run (its log, weights, optimiser state and evaluation) is byte for byte the run of
/// the same cell alone (`--cell`), with enough trials that the nets learn.
#[test]
fn a_population_task_trains_each_net_as_its_cell_alone_does() {
    let out = dir("pop");
    std::fs::create_dir_all(&out).unwrap();
    let quick = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/dqn-quick.toml")).unwrap();
    let config = out.join("dqn.toml");
    std::fs::write(&config, quick.replace("learning_starts = 500", "learning_starts = 60")).unwrap();
    let args = [
        "--densities",
        "0.1",
        "--z",
        "-1,-5",
        "--margins",
        "0",
        "--episodes",
        "90",
        "--eval-episodes",
        "10",
        "--seeds",
        "1,2",
        "--config",
        config.to_str().unwrap(),
    ];
    let run = |dir: &Path, extra: &[&str]| {
        ok(bin().arg("sweep").args(args).arg("--out").arg(dir).args(extra).output().unwrap())
    };
    let together = out.join("together");
    let listed = run(&together, &["--list-cells", "--json"]);
    let cells: serde_json::Value = serde_json::from_slice(&listed.stdout).unwrap();
    let tasks: Vec<u64> = cells.as_array().unwrap().iter().map(|c| c["task"].as_u64().unwrap()).collect();
    // The baselines alone, then the six nets in one population.
    assert_eq!(tasks, [0, 1, 1, 1, 1, 1, 1]);
    assert_eq!(cells[1]["task_id"], "d0.1-net-b-s1+5");
    run(&together, &["--task", "1", "--quiet"]);
    // Four per population at most: two populations of three.
    let listed = run(&out.join("fours"), &["--population", "4", "--list-cells", "--json"]);
    let cells: serde_json::Value = serde_json::from_slice(&listed.stdout).unwrap();
    let tasks: Vec<u64> = cells.as_array().unwrap().iter().map(|c| c["task"].as_u64().unwrap()).collect();
    // Ordered by net, then seed: (b-s1, b-s2, m-1-s1), (m-1-s2, m-5-s1, m-5-s2).
    assert_eq!(tasks, [0, 1, 1, 2, 1, 2, 2], "{cells}");

    let alone = out.join("alone");
    // Cell 5: Net M z = -1, seed 2, the fifth net of the population.
    run(&alone, &["--cell", "5", "--quiet"]);
    let id = "d0.1-net-m-1-s2";
    let (a, b) = (together.join("cells").join(id), alone.join("cells").join(id));
    let state: serde_json::Value = serde_json::from_str(&read(&a.join("train/checkpoint.json"))).unwrap();
    assert!(state["gradient_steps"].as_u64().unwrap() > 20, "the nets learn: {state}");
    for f in ["train/train.csv", "train/online.ot", "train/target.ot", "train/optim.ot", "eval-net-m-1.csv"] {
        let bytes =
            |d: &Path| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", d.display()));
        assert!(bytes(&a) == bytes(&b), "{f} of {id} differs between its population and alone");
    }
    let cell: serde_json::Value = serde_json::from_str(&read(&a.join("cell.json"))).unwrap();
    assert_eq!(cell["trained_with"].as_array().map(Vec::len), Some(5));
    let cell: serde_json::Value = serde_json::from_str(&read(&b.join("cell.json"))).unwrap();
    assert!(cell.get("trained_with").is_none(), "alone: {cell}");
    let _ = std::fs::remove_dir_all(&out);
}
