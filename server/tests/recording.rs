//! Recordings replay bit-identically, and a changed action or hash is caught at its step.

use junction::env::Env;
use junction::env::Moment;
use junction::recording::{replay, state_hash, RecordedStep, Recorder, Recording, RecordingError, StateHash};
use junction::scenario::{builtin_names, Scenario};
use junction::study::play::{play_episode_with, Policy, PolicyKind};
use junction_protocol::Value;

fn record(scenario: &str, policy: PolicyKind, seed: u64, set: &[(&str, toml::Value)]) -> Recording {
    let mut sc = Scenario::load(scenario).unwrap();
    if !set.is_empty() {
        sc = sc.with_overrides(set.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()).unwrap();
    }
    let mut env = Env::new(sc.clone()).unwrap();
    let mut rec = Recorder::new(&sc, seed).unwrap();
    play_episode_with(
        &mut env,
        &Policy { kind: policy, go_action: 3 },
        seed,
        |_| {},
        |e, m| rec.observe(e, m),
    )
    .unwrap();
    rec.finish()
}

#[test]
fn every_builtin_scenario_survives_the_toml_round_trip() {
    for name in builtin_names() {
        let sc = Scenario::load(name).unwrap();
        let text = toml::to_string(&sc).unwrap();
        assert_eq!(Scenario::from_toml(&text).unwrap(), sc, "{name}");
    }
}

#[test]
fn a_replay_equals_the_original_episode() {
    for (scenario, policy, seed) in [
        ("t-junction-left", PolicyKind::GoWhenSafe, 3),
        ("t-junction-left", PolicyKind::Random, 11),
        ("t-junction-right", PolicyKind::Wait, 2),
        ("t-junction-two-egos", PolicyKind::Random, 5),
        ("four-way-two-egos", PolicyKind::GoWhenSafe, 7),
    ] {
        let rec = record(scenario, policy, seed, &[("traffic.density", toml::Value::Float(0.2))]);
        assert!(!rec.steps.is_empty());
        assert!(rec.outcomes.iter().all(Option::is_some), "{scenario}: every trial ended");
        // Through the file format, as `junction replay` reads it.
        let back = Recording::from_json(&rec.to_json()).unwrap();
        assert_eq!(back, rec);
        let mut moments = (0, 0, 0);
        let r = replay(&back, |_, m| match m {
            Moment::Reset => moments.0 += 1,
            Moment::World => moments.1 += 1,
            Moment::Decision { .. } => moments.2 += 1,
        })
        .unwrap_or_else(|e| panic!("{scenario}: {e}"));
        assert_eq!(r.steps, rec.steps.len());
        assert!(r.done);
        assert_eq!(r.outcomes, rec.outcomes);
        assert_eq!(moments.0, 1);
        assert_eq!(moments.2, rec.steps.len());
        assert!(moments.1 >= moments.2);
    }
}

#[test]
fn a_changed_action_or_hash_is_caught_at_its_step() {
    let rec = record("t-junction-left", PolicyKind::Wait, 9, &[]);
    assert_eq!(rec.steps.len(), 100, "wait times out after the trial's 100 decisions");
    let mut tampered = rec.clone();
    tampered.steps[40].actions = vec![3];
    match replay(&tampered, |_, _| {}) {
        // A go (if offered) or the same wait (if not: replaced, but `replaced` is not hashed).
        Err(RecordingError::Mismatch { step, .. }) => assert_eq!(step, 41),
        Err(other) => panic!("{other}"),
        Ok(_) => {
            // Go was not offered at step 41, so the env replaced it by wait: same outputs.
            let mut env = Env::new(tampered.scenario().unwrap()).unwrap();
            env.reset(9, None).unwrap();
            for s in &rec.steps[..40] {
                env.step(&s.actions).unwrap();
            }
            assert!(!env.decision(0).offered(3));
        }
    }
    let mut tampered = rec.clone();
    tampered.steps[7].hash = StateHash(tampered.steps[7].hash.0 ^ 1);
    let e = replay(&tampered, |_, _| {}).unwrap_err();
    assert!(matches!(e, RecordingError::Mismatch { step: 8, .. }), "{e}");
    assert!(e.to_string().starts_with("step 8 differs"), "{e}");
    let mut tampered = rec.clone();
    tampered.reset_hash = StateHash(0);
    assert!(matches!(replay(&tampered, |_, _| {}), Err(RecordingError::Mismatch { step: 0, .. })));
    let mut tampered = rec.clone();
    tampered.seed += 1;
    assert!(matches!(replay(&tampered, |_, _| {}), Err(RecordingError::Mismatch { step: 0, .. })));
    let mut longer = rec.clone();
    longer.steps.push(RecordedStep { actions: vec![0], hash: StateHash(0) });
    assert!(matches!(replay(&longer, |_, _| {}), Err(RecordingError::Ended { done: 100, recorded: 101 })));
}

#[test]
fn a_go_in_place_of_a_wait_is_caught() {
    let rec = record("t-junction-left", PolicyKind::Wait, 9, &[]);
    // The first step at which a go was offered: going there changes everything after it.
    let mut env = Env::new(rec.scenario().unwrap()).unwrap();
    env.reset(rec.seed, None).unwrap();
    let mut k = 0;
    while !env.decision(0).offered(3) {
        env.step(&rec.steps[k].actions).unwrap();
        k += 1;
    }
    let mut tampered = rec.clone();
    tampered.steps[k].actions = vec![3];
    let e = replay(&tampered, |_, _| {}).unwrap_err();
    assert!(matches!(e, RecordingError::Mismatch { step, .. } if step == k + 1), "{e}");
}

/// What a client writes: a built-in name, overrides and reset options as the protocol's values,
/// with the hashes it computed from the replies (here: from the env the server would run).
#[test]
fn a_client_style_recording_with_overrides_and_options_replays() {
    let overrides: junction_protocol::Overrides = [("density".to_string(), Value::Float(0.25))].into();
    let options: junction_protocol::Overrides = [("margin".to_string(), Value::Float(8.0))].into();
    let base = Scenario::load("t-junction-left").unwrap();
    let made = base.with_overrides(junction::scenario::overrides_table(&overrides)).unwrap();
    let mut env = Env::new(made).unwrap();
    env.reset(77, Some(&junction::scenario::overrides_table(&options))).unwrap();
    let mut rec = Recording {
        format: junction::recording::FORMAT.into(),
        version: junction::recording::VERSION,
        producer: Some("test".into()),
        scenario: Some("t-junction-left".into()),
        toml: None,
        overrides,
        options: Some(options),
        seed: 77,
        agents: vec!["ego".into()],
        reset_hash: state_hash(&env),
        steps: Vec::new(),
        outcomes: Vec::new(),
    };
    while !env.done() {
        let a = if env.decision(0).offered(3) { 3 } else { 0 };
        env.step(&[a]).unwrap();
        rec.steps.push(RecordedStep { actions: vec![a], hash: state_hash(&env) });
    }
    let json = rec.to_json();
    assert!(json.contains("\"density\": 0.25"), "{json}");
    let r = replay(&Recording::from_json(&json).unwrap(), |_, _| {}).unwrap();
    assert!(r.done);
    // Without the options the same actions give another episode.
    let mut plain = rec.clone();
    plain.options = None;
    assert!(replay(&plain, |_, _| {}).is_err());
}

#[test]
fn unreadable_recordings_are_refused_clearly() {
    let rec = record("t-junction-left", PolicyKind::GoWhenSafe, 1, &[]);
    let mut v: serde_json::Value = serde_json::from_str(&rec.to_json()).unwrap();
    v["version"] = 2.into();
    let e = Recording::from_json(&v.to_string()).unwrap_err();
    assert!(e.to_string().contains("version 2"), "{e}");
    v["version"] = 1.into();
    v["format"] = "something-else".into();
    assert!(Recording::from_json(&v.to_string()).is_err());
    let mut both = rec.clone();
    both.scenario = Some("t-junction-left".into());
    assert!(matches!(replay(&both, |_, _| {}), Err(RecordingError::Format(_))));
    let mut unknown = rec.clone();
    unknown.toml = None;
    unknown.scenario = Some("no-such-scenario".into());
    assert!(matches!(replay(&unknown, |_, _| {}), Err(RecordingError::Scenario(_))));
    let mut agents = rec;
    agents.agents = vec!["someone".into()];
    assert!(matches!(replay(&agents, |_, _| {}), Err(RecordingError::Format(_))));
    assert!(Recording::from_json("{").is_err());
}
