//! End-to-end checks of `train` and `eval` on short runs: safety during training,
//! checkpoints that load and act the same, determinism, resume, and the --via path.

use junction::scenario::{RewardKind, Scenario};
use junction::study::play::{Policy, PolicyKind};
use junction_baselines::agent::Agent;
use junction_baselines::checkpoint::{self, LOG_FILE};
use junction_baselines::config::DqnConfig;
use junction_baselines::eval::{eval, play_greedy, EvalOptions, PolicySpec};
use junction_baselines::remote::Remote;
use junction_baselines::scenario::Overrides;
use junction_baselines::source::{InProcess, Source};
use junction_baselines::train::{train, TrainOptions, TrainReport};
use junction_client::local::{find_binary, LocalServer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The reference net with a schedule short enough that a few hundred trials learn something.
fn short_config() -> DqnConfig {
    let mut c = DqnConfig::reference();
    c.dqn.learning_starts = 64;
    c.dqn.target_update = 50;
    c.replay.capacity = 5_000;
    c.explore.decay_episodes = 100;
    c.train.checkpoint_every = 50;
    c
}

fn scenario(reward: RewardKind, z: Option<f64>) -> Scenario {
    let o = Overrides { reward: Some(reward), z, ..Default::default() };
    junction_baselines::scenario::load("t-junction-left", &o).unwrap()
}

fn out_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("junction-baselines-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn options(sc: &Scenario, out: &Path, episodes: u64, seed: u64, resume: bool) -> TrainOptions {
    let overrides =
        Overrides { reward: Some(sc.reward.kind), z: Some(sc.reward.margin.timeout), ..Default::default() };
    TrainOptions {
        scenario: sc.clone(),
        source: ("t-junction-left".into(), overrides),
        config: short_config(),
        episodes,
        out: out.to_path_buf(),
        seed,
        resume,
        quiet: true,
        on_episode: None,
    }
}

fn run(sc: &Scenario, out: &Path, episodes: u64, seed: u64) -> (TrainReport, Agent) {
    tch::set_num_threads(1);
    let mut source = InProcess::new(sc.clone()).unwrap();
    train(&mut source, &options(sc, out, episodes, seed, false)).unwrap()
}

fn csv(dir: &Path) -> String {
    std::fs::read_to_string(dir.join(LOG_FILE)).unwrap()
}

/// Observations an agent meets: the decision states of random trials.
fn observations(sc: &Scenario, trials: u64) -> Vec<(Vec<f32>, Vec<u8>)> {
    let mut src = InProcess::new(sc.clone()).unwrap();
    let policy = Policy { kind: PolicyKind::Random, go_action: 1 };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut seen = Vec::new();
    for k in 0..trials {
        src.reset(500 + k).unwrap();
        while !src.done() {
            seen.push((src.observations().to_vec(), src.masks().to_vec()));
            let a = policy.act(src.env().decision(0), &mut rng) as i64;
            src.step(&[a]).unwrap();
        }
    }
    seen
}

#[test]
fn short_training_has_no_collisions_and_writes_a_loadable_checkpoint() {
    let sc = scenario(RewardKind::Margin, Some(-1.0));
    let out = out_dir("short");
    let (report, trained) = run(&sc, &out, 200, 11);
    assert_eq!(report.totals.trials, 200);
    assert_eq!(report.totals.collisions, 0, "a collision during training: {report:?}");
    assert!(report.gradient_steps > 100, "it learned: {report:?}");
    let log = csv(&out);
    assert_eq!(log.lines().count(), 201, "header and one row per trial");
    assert!(!log.contains("collision"));
    let with_loss =
        log.lines().skip(1).filter(|l| l.split(',').nth(7).is_some_and(|x| !x.is_empty())).count();
    // (With the 200 m shield range two go profiles are offered, so trials are shorter and the
    // replay fills later than with one: 98 of 200 trials come after the first gradient step.)
    assert!(with_loss > 80, "the loss is logged once learning runs ({with_loss} rows)");

    let (loaded, state) = checkpoint::load(&out).unwrap();
    assert_eq!(state.episodes_done, 200);
    assert_eq!(state.gradient_steps, report.gradient_steps);
    assert_eq!(state.scenario().unwrap(), sc, "the checkpoint keeps the training scenario");
    // A checkpoint whose scenario.toml no longer reads is rebuilt from its source and overrides.
    let mut stale = state.clone();
    stale.scenario_toml.push_str("\n[no_such_table]\nx = 1\n");
    assert_eq!(stale.scenario().unwrap(), sc);

    // The reloaded net acts exactly as the trained one.
    let seen = observations(&sc, 40);
    assert!(seen.len() > 60);
    let mut differ = 0;
    for (obs, mask) in &seen {
        assert_eq!(trained.q_values(obs), loaded.q_values(obs));
        assert_eq!(trained.greedy(obs, mask), loaded.greedy(obs, mask));
        differ += (trained.greedy(obs, mask) != 0) as u32;
    }
    assert!(differ > 0, "the net goes at some point");

    // eval loads it by directory, and is safe too.
    let summary = eval(EvalOptions {
        policy: PolicySpec::parse(out.to_str().unwrap()),
        scenario: None,
        overrides: Overrides::default(),
        set: Default::default(),
        go_accel: 1.5,
        episodes: 30,
        seed: 0,
        trials: Some(out.join("eval.csv")),
        each: None,
        via: None,
    })
    .unwrap();
    assert_eq!(std::fs::read_to_string(out.join("eval.csv")).unwrap().lines().count(), 31);
    assert_eq!(summary.episodes, 30);
    assert_eq!(summary.collisions, 0);
    let mut src = InProcess::new(sc.clone()).unwrap();
    let again = play_greedy(&loaded, &mut src, 30, 0, None, &mut || {}).unwrap();
    assert_eq!((again.successes, again.timeouts), (summary.successes, summary.timeouts));
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn the_same_seed_gives_the_same_run_and_resume_continues_it() {
    let sc = scenario(RewardKind::Braking, None);
    let (a, b) = (out_dir("seed-a"), out_dir("seed-b"));
    let (ra, agent_a) = run(&sc, &a, 120, 5);
    let (rb, agent_b) = run(&sc, &b, 120, 5);
    assert!(ra.gradient_steps > 50);
    assert_eq!(csv(&a), csv(&b), "same seed, same trials, same ε and losses");
    for (obs, _) in observations(&sc, 10) {
        assert_eq!(agent_a.q_values(&obs), agent_b.q_values(&obs), "same weights");
    }
    assert_eq!((ra.transitions, ra.gradient_steps), (rb.transitions, rb.gradient_steps));
    let c = out_dir("seed-c");
    run(&sc, &c, 120, 6);
    assert_ne!(csv(&a), csv(&c), "another seed, other trials");

    // A second start into the same directory is refused; --resume goes on to 160 trials.
    let mut src = InProcess::new(sc.clone()).unwrap();
    let refused = train(&mut src, &options(&sc, &a, 160, 5, false));
    assert!(refused.is_err_and(|e| e.to_string().contains("--resume")));
    let (resumed, _) = train(&mut src, &options(&sc, &a, 160, 5, true)).unwrap();
    assert_eq!(resumed.episodes, 160);
    assert_eq!(resumed.summary.episodes, 40, "only the new trials are run");
    assert!(resumed.gradient_steps > ra.gradient_steps);
    let log = csv(&a);
    let episodes: Vec<u64> =
        log.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
    assert_eq!(episodes, (0..160).collect::<Vec<_>>());
    assert!(log.starts_with(&csv(&b)), "the first 120 trials are kept as they were");
    // Weights, optimiser state, replay, ε and rng all come back: the resumed run is the
    // uninterrupted one, trial for trial.
    let d = out_dir("seed-d");
    let (whole, _) = run(&sc, &d, 160, 5);
    assert_eq!(log, csv(&d));
    assert_eq!((resumed.transitions, resumed.gradient_steps), (whole.transitions, whole.gradient_steps));
    // A resume with another seed is refused.
    let other = train(&mut src, &options(&sc, &a, 200, 9, true));
    assert!(other.is_err_and(|e| e.to_string().contains("seed")));
    for dir in [a, b, c, d] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

/// A real `junction serve` on a free loopback port (killed when dropped), as the client's tests do.
fn start_server() -> LocalServer {
    let bin = find_binary()
        .expect("no junction server binary: run `cargo build --release -p junction` or set JUNCTION_BIN");
    LocalServer::start(&bin, 1, Duration::from_secs(30)).expect("start junction serve")
}

#[test]
fn in_process_and_via_runs_of_one_seed_see_the_same_episodes() {
    let server = start_server();
    let sc = scenario(RewardKind::Margin, Some(-5.0));
    let (local, remote) = (out_dir("local"), out_dir("via"));
    let (rl, _) = run(&sc, &local, 80, 21);
    tch::set_num_threads(1);
    let mut via = Remote::connect(server.endpoint(), &sc).unwrap();
    assert_eq!(via.spec(), InProcess::new(sc.clone()).unwrap().spec());
    let (rv, _) = train(&mut via, &options(&sc, &remote, 80, 21, false)).unwrap();
    assert!(rl.gradient_steps > 20);
    assert_eq!(csv(&local), csv(&remote), "same trials, actions, rewards and losses");
    assert_eq!(rl.summary.env_steps, rv.summary.env_steps);
    for dir in [local, remote] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn built_in_policies_evaluate_as_junction_simulate_does() {
    for (kind, margin) in [(PolicyKind::Random, 0.0), (PolicyKind::GoWhenSafe, 4.0)] {
        let o = Overrides { margin: Some(margin), ..Default::default() };
        let report = eval(EvalOptions {
            policy: PolicySpec::Builtin(kind),
            scenario: None,
            overrides: o,
            set: Default::default(),
            go_accel: 1.5,
            episodes: 40,
            seed: 100,
            trials: None,
            each: None,
            via: None,
        })
        .unwrap();
        let sc = junction_baselines::scenario::load("t-junction-left", &o).unwrap();
        let mut expected =
            junction::study::play::simulate(sc, &Policy { kind, go_action: 3 }, 40, 100, || {}).unwrap();
        let mut got = report;
        (got.seconds, got.env_steps_per_second, expected.seconds, expected.env_steps_per_second) =
            (0.0, 0.0, 0.0, 0.0);
        assert_eq!(got, expected, "{kind:?}");
    }
}
