//! Work budgets (issue 30): a request's work is metered as it runs against `max_request_work`,
//! shared equally by its envs; an env whose share runs out stops, is named in the
//! `limit_exceeded` reply and must be reset, and nothing else changes. Through the server's
//! request handler (`State::handle`, the code behind the socket); no timing.

use junction::server::handler::{Config, State};
use junction_protocol::{
    decode, encode, Actions, Autoreset, BatchReply, ErrorCode, ErrorReply, HelloReply, Limits, Make,
    MakeReply, Overrides, Reset, Step, Value,
};

fn state(work: u64) -> State {
    let limits = Limits { max_request_work: work, ..Limits::default() };
    State::new(Config { limits, threads: 2 }).unwrap()
}

fn make(s: &mut State, peer: &[u8], n: u32, overrides: Overrides) -> u64 {
    let m = Make {
        cmd: "make".into(),
        v: Some(1),
        id: Some(1),
        scenario: Some("t-junction-left".into()),
        toml: None,
        overrides: Some(overrides),
        num_envs: n,
        seed: 7,
        autoreset: Autoreset::NextStep,
    };
    let r: MakeReply = decode(&s.handle(peer, &encode(&m))).expect("make");
    r.handle
}

fn reset_msg(handle: u64, envs: Option<Vec<u32>>, options: Option<Overrides>) -> Vec<u8> {
    encode(&Reset {
        cmd: "reset".into(),
        v: Some(1),
        id: Some(2),
        handle,
        seed: None,
        seeds: None,
        options,
        envs,
    })
}

fn step_msg(handle: u64, actions: Vec<i64>) -> Vec<u8> {
    encode(&Step { cmd: "step".into(), v: Some(1), id: Some(3), handle, actions: Actions::List(actions) })
}

fn error(reply: &[u8]) -> ErrorReply {
    decode(reply).unwrap_or_else(|e| panic!("not an error reply ({e})"))
}

fn batch(reply: &[u8]) -> BatchReply {
    decode(reply).unwrap_or_else(|e| panic!("not a batch reply ({e}): {:?}", decode::<ErrorReply>(reply)))
}

/// `hello` reports the budget.
#[test]
fn hello_reports_max_request_work() {
    let mut s = state(12_345);
    let r: HelloReply = decode(&s.handle(
        b"a",
        &encode(&[("cmd", "hello")].into_iter().collect::<std::collections::BTreeMap<_, _>>()),
    ))
    .unwrap();
    assert_eq!(r.limits.max_request_work, 12_345);
    let r: HelloReply = decode(&state(u64::MAX / 2).handle(b"a", b"\x81\xa3cmd\xa5hello")).unwrap();
    assert_eq!(r.limits.max_request_work, u64::MAX / 2);
}

/// A budget that suffices changes nothing: the replies are byte for byte those of a server
/// whose budget is never reached.
#[test]
fn metering_changes_no_reply() {
    let (mut tight, mut free) = (state(4 * 300_000), state(u64::MAX));
    let (a, b) = (make(&mut tight, b"p", 4, Overrides::new()), make(&mut free, b"p", 4, Overrides::new()));
    assert_eq!(tight.handle(b"p", &reset_msg(a, None, None)), free.handle(b"p", &reset_msg(b, None, None)));
    for k in 0..60i64 {
        let actions: Vec<i64> = (0..4).map(|e| (k + e) % 3).collect();
        let x = tight.handle(b"p", &step_msg(a, actions.clone()));
        assert_eq!(x, free.handle(b"p", &step_msg(b, actions)), "step {k}");
        batch(&x);
    }
}

/// Finding 3 of issue 30: a reset whose options rebuild every env's road with an hour of
/// free-flow profile at dt 0.01 is cut before any env is rebuilt (the rebuild is charged
/// before it is built); every env is named, a step is refused until they are reset, another
/// client's handle is untouched, and a plain reset then works.
#[test]
fn a_reset_past_its_budget_names_the_cut_envs_and_leaves_them_to_be_reset() {
    let mut s = state(50_000_000);
    let mine = make(&mut s, b"me", 8, Overrides::new());
    let theirs = make(&mut s, b"you", 2, Overrides::new());
    let before = s.handle(b"you", &reset_msg(theirs, None, None));
    batch(&before);
    batch(&s.handle(b"me", &reset_msg(mine, None, None)));
    let options: Overrides = [
        ("time.warmup".to_string(), Value::Float(3600.0)),
        ("time.dt".to_string(), Value::Float(0.01)),
        ("time.settle".to_string(), Value::Float(0.0)),
        ("time.max_start_wait".to_string(), Value::Float(0.0)),
        ("sensing.warmup".to_string(), Value::Float(0.0)),
    ]
    .into();
    let r = error(&s.handle(b"me", &reset_msg(mine, Some(vec![1, 2, 5]), Some(options))));
    assert_eq!(r.error.code, ErrorCode::LimitExceeded, "{}", r.error.message);
    assert_eq!(r.error.envs, Some(vec![1, 2, 5]), "{}", r.error.message);
    assert!(r.error.message.contains("max_request_work"), "{}", r.error.message);
    let refused = error(&s.handle(b"me", &step_msg(mine, vec![0; 8])));
    assert_eq!(refused.error.code, ErrorCode::EpisodeOver);
    assert!(refused.error.message.contains("env 1") && refused.error.message.contains("reset"));
    // The other client's envs are as they were: its next step is that of a server that never
    // saw the cut request.
    let mut alone = state(50_000_000);
    make(&mut alone, b"me", 8, Overrides::new()); // so that the handle keys match
    let same = make(&mut alone, b"you", 2, Overrides::new());
    assert_eq!(alone.handle(b"you", &reset_msg(same, None, None)), before);
    assert_eq!(
        s.handle(b"you", &step_msg(theirs, vec![0, 1])),
        alone.handle(b"you", &step_msg(same, vec![0, 1]))
    );
    // Resetting the cut envs makes the handle whole again.
    batch(&s.handle(b"me", &reset_msg(mine, Some(vec![1, 2, 5]), None)));
    batch(&s.handle(b"me", &step_msg(mine, vec![0; 8])));
}

/// A step's work is metered too: a fast-forwarded go of a slow ego on a long trial is cut
/// mid-step when its share runs out, the env is named and must be reset.
#[test]
fn a_step_past_its_budget_is_cut_mid_step() {
    // A go that never clears the junction, run to `time.max_go_steps` (100,000 world steps).
    let toml =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/t-junction-left.toml"))
            .unwrap()
            .replacen("target_speed = 8.0", "target_speed = 1e-9", 1)
            .replacen("enabled = true", "enabled = false", 1);
    let mut s = state(200_000);
    let m = Make {
        cmd: "make".into(),
        v: Some(1),
        id: Some(1),
        scenario: None,
        toml: Some(toml),
        overrides: Some([("time.max_go_steps".to_string(), Value::Int(100_000))].into()),
        num_envs: 1,
        seed: 3,
        autoreset: Autoreset::NextStep,
    };
    let h = decode::<MakeReply>(&s.handle(b"me", &encode(&m))).unwrap().handle;
    batch(&s.handle(b"me", &reset_msg(h, None, None)));
    let r = error(&s.handle(b"me", &step_msg(h, vec![1])));
    assert_eq!(
        (r.error.code, r.error.envs),
        (ErrorCode::LimitExceeded, Some(vec![0])),
        "{}",
        r.error.message
    );
    assert_eq!(error(&s.handle(b"me", &step_msg(h, vec![0]))).error.code, ErrorCode::EpisodeOver);
    batch(&s.handle(b"me", &reset_msg(h, None, None)));
    batch(&s.handle(b"me", &step_msg(h, vec![0])));
}

/// The sizes admission computes from the scenario alone are those of the env once built.
#[test]
fn sizes_computed_before_building_match_the_built_env() {
    use junction::env::size::EnvSize;
    use junction::env::Env;
    for name in junction::scenario::builtin_names() {
        let sc = junction::scenario::Scenario::load(name).unwrap();
        let size = EnvSize::of(&sc);
        let env = Env::new(sc.clone()).unwrap();
        assert_eq!(size.obs_len as usize, env.spec().obs_len, "{name}");
        assert_eq!(size.n_actions as usize, env.spec().n_actions, "{name}");
        assert_eq!(size.agents as usize, env.n_agents(), "{name}");
        // A step reply of 64 envs is its blocks plus some hundred bytes of keys and infos.
        let mut s = state(u64::MAX);
        let h = {
            let m = Make {
                cmd: "make".into(),
                v: Some(1),
                id: Some(1),
                scenario: Some(name.to_string()),
                toml: None,
                overrides: None,
                num_envs: 64,
                seed: 7,
                autoreset: Autoreset::NextStep,
            };
            decode::<MakeReply>(&s.handle(b"p", &encode(&m))).unwrap().handle
        };
        batch(&s.handle(b"p", &reset_msg(h, None, None)));
        let reply = s.handle(b"p", &step_msg(h, vec![0; 64 * size.agents as usize]));
        let blocks = 64 * size.reply_bytes;
        assert!(
            reply.len() as u64 >= blocks && (reply.len() as u64) < blocks + 4096,
            "{name}: {} vs {blocks}",
            reply.len()
        );
    }
}

/// Every built-in is admitted with the largest handle; scenarios beyond a limit are refused at
/// `make`, before anything is built, naming the field and the flag (findings 4, 5 and 10 of
/// issue 30), and so are reset options that would exceed one.
#[test]
fn admission_refuses_oversized_scenarios_by_name_and_admits_every_builtin() {
    use junction::server::admit::Admission;
    let a = Admission::default();
    for name in junction::scenario::builtin_names() {
        let sc = junction::scenario::Scenario::load(name).unwrap();
        a.admit(&sc, 4096).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let cases: [(&[(&str, Value)], &str); 4] = [
        (
            &[
                ("road.arm_length", Value::Float(5000.0)),
                ("traffic.density", Value::Float(1.0)),
                ("time.dt", Value::Float(1.0)),
                ("traffic.idm.stepping", Value::Float(0.01)),
                ("sensing.range", Value::Float(5000.0)),
            ],
            "--max-road-sensing",
        ),
        (
            &[("time.dt", Value::Float(1.0)), ("traffic.idm.stepping", Value::Float(0.01))],
            "--max-idm-sub-steps",
        ),
        (&[("observation.bins", Value::Int(1000))], "--max-bins"),
        (&[("shield.horizon_steps", Value::Int(10_000))], "--max-plan-steps"),
    ];
    let mut s = state(u64::MAX);
    for (overrides, flag) in cases {
        let o: Overrides = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
        let m = Make {
            cmd: "make".into(),
            v: Some(1),
            id: Some(1),
            scenario: Some("t-junction-left".into()),
            toml: None,
            overrides: Some(o.clone()),
            num_envs: 2048,
            seed: 7,
            autoreset: Autoreset::NextStep,
        };
        let r = error(&s.handle(b"p", &encode(&m)));
        assert_eq!(r.error.code, ErrorCode::LimitExceeded, "{flag}: {}", r.error.message);
        assert!(r.error.message.contains(flag), "{flag}: {}", r.error.message);
        if flag != "--max-bins" {
            // The same through a reset's options (bins would change the observation space).
            let h = make(&mut s, b"p", 2, Overrides::new());
            let r = error(&s.handle(b"p", &reset_msg(h, None, Some(o))));
            assert!(
                r.error.code == ErrorCode::LimitExceeded && r.error.message.contains(flag),
                "{}",
                r.error.message
            );
        }
    }
    // The reply's size: 2048 envs of 100 bins are admitted by the default, not by a 1 MB limit.
    let small = Admission { max_reply_bytes: 1 << 20, ..Admission::default() };
    let sc = junction::scenario::Scenario::load("t-junction-left")
        .unwrap()
        .with_overrides([("observation.bins".to_string(), toml::Value::Integer(100))].into_iter().collect())
        .unwrap();
    a.admit(&sc, 2048).unwrap();
    let e = small.admit(&sc, 2048).unwrap_err();
    assert!(e.contains("--max-reply-bytes") && e.contains("2048 envs"), "{e}");
    let big = Admission { max_env_bytes: 10_000, ..Admission::default() };
    assert!(big.admit(&sc, 1).unwrap_err().contains("--max-env-bytes"));
}
