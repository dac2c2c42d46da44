//! The client against a real `junction serve`: episodes, batches, autoreset modes, every error
//! class, and a server that dies mid-session.

mod common;

use common::{client, random_offered, server, TIMEOUT};
use junction_client::protocol::{encode, Bare, Hello, PROTOCOL_VERSION};
use junction_client::{Autoreset, Client, EnvSet, Error, ErrorCode, MakeOptions, ResetOptions, Value};
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::time::{Duration, Instant};

fn server_code(r: Result<impl std::fmt::Debug, Error>) -> ErrorCode {
    match r {
        Err(Error::Server { code, message }) => {
            assert!(!message.is_empty(), "an error reply carries a message");
            code
        }
        other => panic!("expected a server error, got {other:?}"),
    }
}

#[test]
fn hello_and_scenarios() {
    let srv = server();
    let mut c = client(&srv);
    let h = c.hello().unwrap();
    assert!(h.ok);
    assert_eq!(h.protocol, PROTOCOL_VERSION);
    assert!(h.server.starts_with("junction "), "{}", h.server);
    assert_eq!(h.threads, 2);
    let names: Vec<String> = c.scenarios().unwrap().into_iter().map(|s| s.name).collect();
    for want in ["t-junction-left", "t-junction-two-egos"] {
        assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
    }
}

#[test]
fn full_episodes_with_next_step_autoreset() {
    let srv = server();
    let mut c = client(&srv);
    let envs = c.make(&MakeOptions::builtin("t-junction-left").seed(11)).unwrap();
    let (na, obs_len, n_actions) = (envs.spec.agents.len(), envs.spec.obs_len, envs.spec.n_actions);
    assert_eq!((na, n_actions), (1, 4));
    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    assert_eq!(batch.info(0).and_then(|i| i.seed), Some(11), "first episode seed = make seed + 0");
    assert_eq!(batch.observations().shape(), &[1, na, obs_len]);
    assert_eq!(batch.masks().shape(), &[1, na, n_actions]);
    assert!(batch.zero_copy(), "observations should be views over the reply bytes");
    let mut rng = StdRng::seed_from_u64(5);
    let mut finished = Vec::new();
    let mut steps = 0;
    while finished.len() < 3 {
        if batch.active()[[0, 0]] {
            assert_eq!(batch.masks()[[0, 0, 0]], 1, "wait is always offered to an active agent");
        } else {
            assert!(batch.masks().iter().all(|&m| m == 0), "nothing is offered to a finished agent");
        }
        assert!(batch.observations().iter().all(|x| x.is_finite()));
        let done_before = batch.env_done(0);
        batch = c.step(&envs, &random_offered(&batch, &mut rng)).unwrap();
        steps += 1;
        assert!(steps < 2000, "episodes must end");
        if done_before {
            // Next-step autoreset: this step only reset the env.
            let info = batch.info(0).expect("reset info");
            assert!(info.reset && info.seed.is_some());
            assert_eq!(batch.rewards()[[0, 0]], 0.0);
            assert!(!batch.env_done(0));
            continue;
        }
        if let Some(ep) = batch.info(0).and_then(|i| i.agents[0].episode.clone()) {
            assert!(["success", "collision", "timeout"].contains(&ep.outcome.as_str()), "{ep:?}");
            assert!(batch.terminated()[[0, 0]] || batch.truncated()[[0, 0]]);
            assert!(!batch.active()[[0, 0]]);
            assert!(batch.env_done(0));
            assert!(ep.decision_steps >= 1 && ep.decision_steps <= envs.spec.decision_steps);
            finished.push(ep);
        }
    }
    c.close(envs).unwrap();
}

#[test]
fn batched_steps_16_envs_two_agents() {
    let srv = server();
    let mut c = client(&srv);
    let envs = c.make(&MakeOptions::builtin("t-junction-two-egos").num_envs(16).seed(100)).unwrap();
    let na = envs.spec.agents.len();
    assert_eq!(na, 2);
    assert_eq!(envs.action_count(), 32);
    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    let seeds: Vec<u64> = (0..16).map(|e| batch.info(e).unwrap().seed.unwrap()).collect();
    assert_eq!(seeds, (100..116).collect::<Vec<u64>>(), "env i's first seed is seed + i");
    assert_eq!(batch.observations().shape(), &[16, 2, envs.spec.obs_len]);
    assert_eq!(batch.rewards().shape(), &[16, 2]);
    // Envs with different seeds see different traffic.
    assert_ne!(
        batch.observations().slice(ndarray::s![0, .., ..]),
        batch.observations().slice(ndarray::s![1, .., ..])
    );
    let mut rng = StdRng::seed_from_u64(1);
    let mut episodes = 0;
    for _ in 0..150 {
        batch = c.step(&envs, &random_offered(&batch, &mut rng)).unwrap();
        assert_eq!(batch.num_envs(), 16);
        for info in batch.infos() {
            episodes += info.agents.iter().filter(|a| a.episode.is_some()).count();
        }
    }
    assert!(episodes >= 16, "150 steps of 16 envs finish many trials, got {episodes}");
}

#[test]
fn same_step_autoreset_reports_final_observation() {
    let srv = server();
    let mut c = client(&srv);
    let opts = MakeOptions::builtin("t-junction-left").num_envs(4).seed(3).autoreset(Autoreset::SameStep);
    let envs = c.make(&opts).unwrap();
    c.reset(&envs, &ResetOptions::default()).unwrap();
    let go = vec![1; 4]; // the gentlest go, replaced by wait while not offered
    let mut seen = 0;
    for _ in 0..300 {
        let batch = c.step(&envs, &go).unwrap();
        for e in 0..4 {
            let Some(info) = batch.info(e) else { continue };
            if info.agents.first().is_some_and(|a| a.episode.is_some()) {
                assert!(info.reset, "same step: reset in the finishing step");
                let last = batch.final_observation(e).unwrap().expect("final_obs");
                assert_eq!(last.shape(), &[1, envs.spec.obs_len]);
                assert!(batch.terminated()[[e, 0]], "the finishing step's flags are kept");
                assert!(batch.active()[[e, 0]], "the new episode is running");
                seen += 1;
            }
        }
        if seen >= 4 {
            break;
        }
    }
    assert!(seen >= 4, "only {seen} episodes finished");
}

#[test]
fn disabled_autoreset_needs_a_reset() {
    let srv = server();
    let mut c = client(&srv);
    let opts = MakeOptions::builtin("t-junction-left").num_envs(2).seed(8).autoreset(Autoreset::Disabled);
    let envs = c.make(&opts).unwrap();
    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    let mut steps = 0;
    while !batch.env_done(0) && !batch.env_done(1) {
        batch = c.step(&envs, &[1, 1]).unwrap();
        steps += 1;
        assert!(steps <= 200);
    }
    assert_eq!(server_code(c.step(&envs, &[0, 0])), ErrorCode::EpisodeOver);
    let done: Vec<u32> = (0..2).filter(|&e| batch.env_done(e)).map(|e| e as u32).collect();
    let batch = c.reset(&envs, &ResetOptions::default().only(done.clone())).unwrap();
    for &e in &done {
        assert!(batch.info(e as usize).unwrap().reset);
        assert!(!batch.env_done(e as usize));
    }
}

#[test]
fn reset_seed_is_reproducible() {
    let srv = server();
    let mut c = client(&srv);
    let envs = c.make(&MakeOptions::builtin("t-junction-left").num_envs(3)).unwrap();
    let a = c.reset(&envs, &ResetOptions::seed(42)).unwrap();
    let b = c.reset(&envs, &ResetOptions::seeds(vec![42, 43, 44])).unwrap();
    assert_eq!(a.observations(), b.observations());
    let other = c.make(&MakeOptions::builtin("t-junction-left").seed(43)).unwrap();
    let single = c.reset(&other, &ResetOptions::default()).unwrap();
    assert_eq!(
        single.observations().slice(ndarray::s![0, .., ..]),
        a.observations().slice(ndarray::s![1, .., ..])
    );
}

#[test]
fn steps_in_flight_come_back_to_their_own_wait() {
    let srv = server();
    let mut c = client(&srv);
    let make = |c: &mut Client, seed| {
        let envs = c.make(&MakeOptions::builtin("t-junction-left").num_envs(4).seed(seed)).unwrap();
        c.reset(&envs, &ResetOptions::default()).unwrap();
        envs
    };
    let (a, b) = (make(&mut c, 5), make(&mut c, 6));
    let wait = vec![0; 4];
    // Two steps in flight and a refused one between them; waited for in reverse order.
    let pa = c.step_async(&a, &wait).unwrap();
    let bad = c.step_async(&a, &[0; 3]).unwrap();
    let pb = c.step_async(&b, &wait).unwrap();
    let got_b = c.step_wait(pb).unwrap();
    assert_eq!(server_code(c.step_wait(bad)), ErrorCode::BadAction);
    let got_a = c.step_wait(pa).unwrap();
    // The same steps one at a time, on fresh handles with the same seeds.
    for (seed, got) in [(5, &got_a), (6, &got_b)] {
        let envs = make(&mut c, seed);
        let one = c.step(&envs, &wait).unwrap();
        assert_eq!(one.observations(), got.observations());
        assert_eq!(one.rewards(), got.rewards());
    }
    // Requests one at a time go on normally afterwards.
    assert!(c.hello().unwrap().ok);
}

#[test]
fn every_error_class_comes_back_typed() {
    let srv = server();
    let mut c = client(&srv);
    // unknown_scenario, bad_scenario, bad_override
    assert_eq!(server_code(c.make(&MakeOptions::builtin("no-such-junction"))), ErrorCode::UnknownScenario);
    assert_eq!(server_code(c.make(&MakeOptions::toml("name = [unclosed"))), ErrorCode::BadScenario);
    let typo = MakeOptions::builtin("t-junction-left").set("traffic.densty", Value::Float(0.1));
    assert_eq!(server_code(c.make(&typo)), ErrorCode::BadOverride);
    let wrong_type = MakeOptions::builtin("t-junction-left").set("density", Value::Str("lots".into()));
    assert_eq!(server_code(c.make(&wrong_type)), ErrorCode::BadOverride);
    // limit_exceeded, and a zero-env handle is malformed
    assert_eq!(
        server_code(c.make(&MakeOptions::builtin("t-junction-left").num_envs(100_000))),
        ErrorCode::LimitExceeded
    );
    assert_eq!(
        server_code(c.make(&MakeOptions::builtin("t-junction-left").num_envs(0))),
        ErrorCode::Malformed
    );

    let envs = c.make(&MakeOptions::builtin("t-junction-left").num_envs(2)).unwrap();
    // episode_over: step before the first reset
    assert_eq!(server_code(c.step(&envs, &[0, 0])), ErrorCode::EpisodeOver);
    c.reset(&envs, &ResetOptions::default()).unwrap();
    // bad_action: wrong count, out of range (both sides)
    assert_eq!(server_code(c.step(&envs, &[0])), ErrorCode::BadAction);
    assert_eq!(server_code(c.step(&envs, &[0, 0, 0])), ErrorCode::BadAction);
    assert_eq!(server_code(c.step(&envs, &[0, 4])), ErrorCode::BadAction);
    assert_eq!(server_code(c.step(&envs, &[-1, 0])), ErrorCode::BadAction);
    // bad_override on reset options
    let bad = ResetOptions::default().with_options([("nope".to_string(), Value::Int(1))].into());
    assert_eq!(server_code(c.reset(&envs, &bad)), ErrorCode::BadOverride);
    // unknown_handle: made up, and after close
    let ghost = EnvSet { handle: 9_999, ..envs.clone() };
    assert_eq!(server_code(c.step(&ghost, &[0, 0])), ErrorCode::UnknownHandle);
    // a refused request changed nothing: the envs still step
    c.step(&envs, &[0, 0]).unwrap();
    c.close(envs.clone()).unwrap();
    assert_eq!(server_code(c.step(&envs, &[0, 0])), ErrorCode::UnknownHandle);
    assert_eq!(server_code(c.close(envs)), ErrorCode::UnknownHandle);

    // unknown_command, unsupported_version, malformed: only raw requests can say these.
    let unknown = encode(&Bare { cmd: "teleport".into(), v: Some(PROTOCOL_VERSION), id: None });
    assert_eq!(server_code(c.raw(&unknown)), ErrorCode::UnknownCommand);
    let future = encode(&Hello { cmd: "hello".into(), v: Some(99), id: None, token: None, client: None });
    assert_eq!(server_code(c.raw(&future)), ErrorCode::UnsupportedVersion);
    assert_eq!(server_code(c.raw(b"\xc1 not msgpack")), ErrorCode::Malformed);
    #[derive(serde::Serialize)]
    struct Typo {
        cmd: &'static str,
        num_env: u32,
    }
    assert_eq!(server_code(c.raw(&encode(&Typo { cmd: "make", num_env: 2 }))), ErrorCode::Malformed);
    // raw passes a good reply through
    let ok = c.raw(&encode(&Bare { cmd: "scenarios".into(), v: None, id: None })).unwrap();
    assert!(!ok.is_empty());

    // None of this hurt the server.
    assert!(c.hello().unwrap().ok);
}

#[test]
fn strict_scenario_refuses_unoffered_actions() {
    let srv = server();
    let mut c = client(&srv);
    let strict =
        MakeOptions::builtin("t-junction-left").seed(2).set("env.invalid_action", Value::Str("error".into()));
    let envs = c.make(&strict).unwrap();
    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    // Wait until some go is not offered, then ask for it.
    for _ in 0..200 {
        let masks = batch.masks();
        if let Some(a) = (1..envs.spec.n_actions).find(|&a| masks[[0, 0, a]] == 0) {
            assert_eq!(server_code(c.step(&envs, &[a as i32])), ErrorCode::BadAction);
            return;
        }
        if batch.env_done(0) {
            batch = c.reset(&envs, &ResetOptions::default()).unwrap();
        } else {
            batch = c.step(&envs, &[0]).unwrap();
        }
    }
    panic!("the shield offered every go for 200 steps");
}

#[test]
fn continuous_actions_go_as_float32_and_bad_ones_change_nothing() {
    let srv = server();
    let mut c = client(&srv);
    let cont = || {
        MakeOptions::builtin("t-junction-left")
            .seed(4)
            .num_envs(2)
            .set("env.action", Value::Str("continuous".into()))
            .set("env.fast_forward", Value::Bool(false))
    };
    let (envs, twin) = (c.make(&cont()).unwrap(), c.make(&cont()).unwrap());
    let spec = &envs.spec;
    assert!(spec.is_continuous() && spec.action == "continuous", "{spec:?}");
    assert_eq!(
        (spec.max_accel, spec.safe_accels.len(), spec.obs_len, spec.n_actions),
        (Some(1.5), 15, 175, 16)
    );
    assert!(spec.obs_fields.iter().any(|f| f.name == "safe_accels" && f.offset == 160));
    c.reset(&envs, &ResetOptions::default()).unwrap();
    c.reset(&twin, &ResetOptions::default()).unwrap();
    // Bad actions: refused, naming the env, agent and action; nothing moves.
    for bad in [f32::NAN, f32::INFINITY, 1.5, -1.01, f32::from_bits(1)] {
        match c.step_continuous(&envs, &[0.0, bad]) {
            Err(Error::Server { code: ErrorCode::BadAction, message }) => {
                assert!(message.contains("env 1 agent 0") && message.contains("action"), "{message}")
            }
            other => panic!("{bad}: {other:?}"),
        }
    }
    assert_eq!(
        server_code(c.step(&envs, &[0, 1])),
        ErrorCode::BadAction,
        "int32 actions to a continuous handle"
    );
    for actions in [[0.0, 0.0], [-1.0, 0.4], [1.0, 0.0], [0.2, 0.9]] {
        let a = c.step_continuous(&envs, &actions).unwrap();
        let b = c.step_continuous(&twin, &actions).unwrap();
        assert_eq!(a.observations(), b.observations(), "the refused steps changed nothing");
        assert_eq!((a.rewards(), a.cost()), (b.rewards(), b.cost()));
    }
    // A discrete handle refuses float32 actions.
    let discrete = c.make(&MakeOptions::builtin("t-junction-left")).unwrap();
    assert_eq!(discrete.spec.action, "discrete");
    c.reset(&discrete, &ResetOptions::default()).unwrap();
    assert_eq!(server_code(c.step_continuous(&discrete, &[0.5])), ErrorCode::BadAction);
}

#[test]
fn handles_belong_to_their_client() {
    let srv = server();
    let mut a = client(&srv);
    let mut b = client(&srv);
    let envs = a.make(&MakeOptions::builtin("t-junction-left")).unwrap();
    a.reset(&envs, &ResetOptions::default()).unwrap();
    assert_eq!(server_code(b.step(&envs, &[0])), ErrorCode::UnknownHandle);
    assert_eq!(server_code(b.close(envs.clone())), ErrorCode::UnknownHandle);
    a.step(&envs, &[0]).unwrap();
}

#[test]
fn a_late_reply_is_dropped_not_taken_for_the_next() {
    let srv = server();
    let mut c = client(&srv);
    let envs = c.make(&MakeOptions::builtin("t-junction-left").num_envs(64)).unwrap();
    // 64 resets with a minute of warm-up each take far longer than a millisecond.
    c.set_timeout(Duration::from_millis(1));
    assert!(matches!(c.reset(&envs, &ResetOptions::default()), Err(Error::Timeout { .. })));
    c.set_timeout(TIMEOUT);
    // The reset's reply arrives first and must be skipped.
    let h = c.hello().unwrap();
    assert_eq!(h.protocol, PROTOCOL_VERSION);
    let batch = c.step(&envs, &vec![0; 64]).unwrap();
    assert_eq!(batch.num_envs(), 64);
}

#[test]
fn a_killed_server_gives_an_error_not_a_hang() {
    let mut srv = server();
    let mut c = Client::connect(srv.endpoint(), Duration::from_secs(2)).unwrap();
    let envs = c.make(&MakeOptions::builtin("t-junction-left")).unwrap();
    c.reset(&envs, &ResetOptions::default()).unwrap();
    c.step(&envs, &[0]).unwrap();
    srv.kill();
    for _ in 0..3 {
        let t = Instant::now();
        let r = c.step(&envs, &[0]);
        assert!(matches!(r, Err(Error::Timeout { .. }) | Err(Error::Transport(_))), "{r:?}");
        assert!(t.elapsed() < Duration::from_secs(4), "took {:?}", t.elapsed());
    }
    let t = Instant::now();
    assert!(matches!(c.hello(), Err(Error::Timeout { .. }) | Err(Error::Transport(_))));
    assert!(t.elapsed() < Duration::from_secs(4));
}

#[test]
fn connecting_to_nothing_times_out() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let t = Instant::now();
    // libzmq connects in the background: the first request is what times out.
    let mut c = Client::connect(&format!("tcp://127.0.0.1:{port}"), Duration::from_millis(300)).unwrap();
    let r = c.hello();
    assert!(matches!(r, Err(Error::Timeout { .. })), "{:?}", r.err());
    assert!(t.elapsed() < Duration::from_secs(3));
    assert!(matches!(Client::connect("bogus://x", Duration::from_millis(300)), Err(Error::Transport(_))));
}

#[test]
fn the_random_example_prints_a_summary() {
    // Examples are built beside the test binaries (target/<profile>/examples/).
    let exe = std::env::current_exe().unwrap();
    let example = exe.parent().and_then(|d| d.parent()).unwrap().join("examples/random");
    assert!(example.is_file(), "{} not built", example.display());
    let srv = server();
    let out = std::process::Command::new(&example)
        .args(["--endpoint", srv.endpoint(), "--episodes", "12", "--envs", "4", "--seed", "3"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    for key in [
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
    ] {
        assert!(summary.get(key).is_some(), "{key} missing from {stdout}");
    }
    let n = |k: &str| summary[k].as_u64().unwrap();
    assert_eq!(n("episodes"), 12, "single agent: one trial per episode");
    assert_eq!(n("successes") + n("collisions") + n("timeouts"), 12);
    // Every episode simulates its fresh start (placed traffic, 150 steps of settling) first.
    assert!(n("env_steps") > 12 * 150, "each episode has a 150-step fresh start");
}

#[test]
fn render_returns_an_rgb_frame_and_checks_its_env() {
    let s = server();
    let mut c = client(&s);
    let envs = c.make(&MakeOptions::builtin("t-junction-left").num_envs(2).seed(5)).unwrap();
    c.reset(&envs, &ResetOptions::default()).unwrap();
    let f = c.render(&envs, 1, Some((120, 80))).unwrap();
    assert_eq!((f.width, f.height, f.rgb.len()), (120, 80, 120 * 80 * 3));
    // A top-down road scene is not one flat colour.
    assert!(f.rgb.chunks(3).any(|p| p != &f.rgb[..3]));
    assert_eq!(server_code(c.render(&envs, 2, None)), ErrorCode::Malformed);
}

/// CURVE end to end: keys from `junction keygen`, a server that accepts one client key; that
/// client works, a client with another key and a plain client get no reply.
#[test]
fn curve_connections_are_encrypted_and_authenticated() {
    use junction_client::{ConnectOptions, CurveKeys};
    let bin = junction_client::local::find_binary().expect("junction binary");
    let dir = std::env::temp_dir().join(format!("junction-curve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("authorized")).unwrap();
    for name in ["server", "alice", "mallory"] {
        let ok = std::process::Command::new(&bin).arg("keygen").arg(dir.join(name)).status().unwrap();
        assert!(ok.success());
    }
    std::fs::copy(dir.join("alice.key"), dir.join("authorized/alice.key")).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp://127.0.0.1:{port}");
    let mut srv = std::process::Command::new(&bin)
        .args(["serve", "--endpoint", &endpoint, "--log-level", "warn", "--curve-secret"])
        .arg(dir.join("server.key_secret"))
        .arg("--curve-authorized")
        .arg(dir.join("authorized"))
        .spawn()
        .unwrap();
    let keys =
        |who: &str| CurveKeys::from_files(&dir.join("server.key"), &dir.join(format!("{who}.key_secret")));
    let opts = ConnectOptions { token: None, curve: Some(keys("alice").unwrap()) };
    let mut alice = Client::connect_with(&endpoint, Duration::from_secs(20), &opts).unwrap();
    let hello = alice.hello().unwrap();
    assert_eq!(hello.auth, "curve");
    let envs = alice.make(&MakeOptions::builtin("t-junction-left").num_envs(2)).unwrap();
    alice.reset(&envs, &ResetOptions::seed(1)).unwrap();
    alice.step(&envs, &[0, 0]).unwrap();
    let opts = ConnectOptions { token: None, curve: Some(keys("mallory").unwrap()) };
    let mut mallory = Client::connect_with(&endpoint, Duration::from_secs(10), &opts).unwrap();
    // The server's refusal in the handshake is reported at once, not as a timeout.
    let refused = mallory.hello().unwrap_err();
    assert_eq!(refused.code(), Some(ErrorCode::Unauthorized), "{refused}");
    assert!(refused.to_string().contains("CURVE key is not authorised"), "{refused}");
    let mut plain = Client::connect(&endpoint, Duration::from_millis(1500)).unwrap();
    match plain.hello() {
        // Which end sees the mechanisms differ first is a race; either way nothing is read.
        Err(Error::Timeout { .. }) => {}
        Err(e) => assert_eq!(e.code(), Some(ErrorCode::Unauthorized), "{e}"),
        Ok(h) => panic!("a plain client was answered: {h:?}"),
    }
    srv.kill().unwrap();
    srv.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

/// The token is the PLAIN password (docs/security.md): the right one is served, and `hello`
/// says how; a wrong one is refused in the handshake with a clear error, not a timeout.
#[test]
fn a_token_is_checked_in_the_handshake() {
    use junction_client::ConnectOptions;
    let bin = junction_client::local::find_binary().expect("junction binary");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp://127.0.0.1:{port}");
    let mut srv = std::process::Command::new(&bin)
        .args(["serve", "--endpoint", &endpoint, "--log-level", "error", "--token", "s3cret"])
        .spawn()
        .unwrap();
    let with = |token: &str| ConnectOptions { token: Some(token.into()), curve: None };
    let mut friend = Client::connect_with(&endpoint, Duration::from_secs(20), &with("s3cret")).unwrap();
    assert_eq!(friend.hello().unwrap().auth, "token");
    let envs = friend.make(&MakeOptions::builtin("t-junction-left").num_envs(2)).unwrap();
    friend.reset(&envs, &ResetOptions::seed(1)).unwrap();
    let mut stranger = Client::connect_with(&endpoint, Duration::from_secs(10), &with("guess")).unwrap();
    let refused = stranger.hello().unwrap_err();
    assert_eq!(refused.code(), Some(ErrorCode::Unauthorized), "{refused}");
    assert!(refused.to_string().contains("the token is wrong"), "{refused}");
    friend.step(&envs, &[0, 0]).unwrap();
    srv.kill().unwrap();
    srv.wait().unwrap();
}
