//! The `junction-baselines` command line: train, resume, eval with --json.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_junction-baselines"))
}

fn last_json(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    serde_json::from_str(text.lines().last().expect("some output")).expect("the last line is JSON")
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("junction-baselines-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn train_resume_and_eval_through_the_command_line() {
    let out = dir("run");
    let o = out.to_str().unwrap();
    let train = |episodes: &str, extra: &[&str]| {
        bin()
            .args(["train", "--reward", "margin", "--z", "-5", "--episodes", episodes, "--out", o, "--json"])
            .args(extra)
            .output()
            .unwrap()
    };
    let first = last_json(&train("30", &[]));
    assert_eq!(first["episodes"], 30);
    assert_eq!(first["totals"]["collisions"], 0);
    assert!(!train("40", &[]).status.success(), "an existing run is not overwritten");
    let resumed = last_json(&train("40", &["--resume"]));
    assert_eq!(resumed["episodes"], 40);
    assert_eq!(resumed["summary"]["episodes"], 10);

    let keys = [
        "episodes",
        "successes",
        "collisions",
        "timeouts",
        "mean_min_distance",
        "mean_braking_steps",
        "mean_decision_steps",
        "env_steps",
        "seconds",
        "env_steps_per_second",
    ];
    for policy in [o, "random", "go-when-safe"] {
        let e = last_json(
            &bin()
                .args(["eval", "--policy", policy, "--episodes", "20", "--margin", "2", "--json"])
                .output()
                .unwrap(),
        );
        for k in keys {
            assert!(e.get(k).is_some(), "{policy}: no '{k}' in {e}");
        }
        assert_eq!(e["episodes"], 20);
        assert_eq!(e["collisions"], 0);
    }
    // --set: any scenario field, applied last. Without the shield and with missed detections
    // the random policy collides on the same traffic where inside the shield it did not; the
    // trained net under the same knob plays its own scenario with the knob on top.
    let eval = |policy: &str, set: &[&str]| {
        let mut c = bin();
        c.args(["eval", "--policy", policy, "--episodes", "60", "--density", "0.1", "--json"]);
        for s in set {
            c.args(["--set", s]);
        }
        last_json(&c.output().unwrap())
    };
    let stressed = eval("random", &["shield.mode=off", "sensing.p_detect=0.9"]);
    assert!(stressed["collisions"].as_u64().unwrap() > 0, "{stressed}");
    assert_eq!(eval("random", &[])["collisions"], 0);
    let net = last_json(
        &bin()
            .args(["eval", "--policy", o, "--episodes", "20", "--json", "--set", "sensing.latency=0.4"])
            .output()
            .unwrap(),
    );
    assert_eq!(net["episodes"], 20);
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn bad_input_fails_with_a_message() {
    let out = dir("bad");
    let o = out.to_str().unwrap();
    let run = |args: &[&str]| bin().args(args).output().unwrap();
    let z_without_margin = run(&["train", "--reward", "braking", "--z", "-1", "--out", o, "--episodes", "1"]);
    assert!(!z_without_margin.status.success());
    assert!(String::from_utf8_lossy(&z_without_margin.stderr).contains("--z"));
    let cfg = out.with_extension("toml");
    std::fs::write(&cfg, "[net]\nkind = \"conv\"\n").unwrap();
    let bad_config = run(&["train", "--reward", "braking", "--out", o, "--config", cfg.to_str().unwrap()]);
    assert!(!bad_config.status.success());
    assert!(String::from_utf8_lossy(&bad_config.stderr).contains("config"));
    for (set, says) in [
        ("nokey=1", "unknown field `nokey`"),
        ("sensing.p_detect=2", "sensing.p_detect"),
        ("sensing.p_detect", "is not KEY=VALUE"),
    ] {
        let o = run(&["eval", "--policy", "random", "--episodes", "1", "--set", set]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "--set {set}: {err}");
    }
    let no_checkpoint = run(&["eval", "--policy", "/nonexistent/run"]);
    assert!(String::from_utf8_lossy(&no_checkpoint.stderr).contains("not a checkpoint directory"));
    let no_server =
        run(&["train", "--reward", "braking", "--out", o, "--episodes", "1", "--via", "tcp://127.0.0.1:9"]);
    assert!(!no_server.status.success());
    let _ = std::fs::remove_file(cfg);
    let _ = std::fs::remove_dir_all(&out);
}
