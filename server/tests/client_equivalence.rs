//! An episode played through the Rust client (`junction-client` → `junction serve`) equals the
//! same episode played in-process with `junction::env::Env`: same scenario, same seeds, same
//! actions → the same observation bits, masks, rewards, flags and episode metrics.
//!
//! It lives here, not in the client crate, so that the client never has the simulator even as a
//! dev-dependency (`cargo tree -p junction-client` shows no server crate).

use junction::env::Outcome;
use junction::env::{Env, EpisodeMetrics};
use junction::scenario::Scenario;
use junction::server::episode_seed;
use junction_client::local::LocalServer;
use junction_client::ndarray::s;
use junction_client::{Autoreset, Batch, Client, Episode, MakeOptions, ResetOptions, Value};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Duration;

fn server(threads: usize) -> LocalServer {
    LocalServer::start(Path::new(env!("CARGO_BIN_EXE_junction")), threads, Duration::from_secs(30))
        .expect("start junction serve")
}

/// What the server's `make` does with `overrides`, done in-process.
fn in_process(name: &str, overrides: &[(&str, toml::Value)]) -> Env {
    let mut sc = Scenario::load(name).unwrap();
    if !overrides.is_empty() {
        sc = sc.with_overrides(overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()).unwrap();
    }
    Env::new(sc).unwrap()
}

fn same_episode(wire: &Episode, local: &EpisodeMetrics) -> bool {
    let outcome = match local.outcome {
        Outcome::Success => "success",
        Outcome::Collision => "collision",
        Outcome::Timeout => "timeout",
    };
    wire.outcome == outcome
        && wire.min_distance.to_bits() == local.min_distance.to_bits()
        && wire.braking_steps == local.braking_steps
        && wire.decision_steps == local.decision_steps
        && wire.time_to_go == local.time_to_go
        && wire.delta_at_go.map(f64::to_bits) == local.delta_at_go.map(f64::to_bits)
        && wire.episode_return.to_bits() == local.episode_return.to_bits()
        && wire.env_steps == local.env_steps
}

/// Env `e` of the reply against the in-process env, bit for bit. `rewards` and flags may come
/// from the finishing step when same-step autoreset already moved the env on.
fn assert_same(batch: &Batch, e: usize, env: &Env, what: &str) {
    let na = env.n_agents();
    let obs_len = env.spec().obs_len;
    let wire: Vec<u32> = batch.observations().slice(s![e, .., ..]).iter().map(|x| x.to_bits()).collect();
    let local: Vec<u32> = env.observations().iter().map(|x| x.to_bits()).collect();
    assert_eq!(wire.len(), na * obs_len);
    assert!(wire == local, "{what}: env {e} observations differ");
    let masks: Vec<u8> = batch.masks().slice(s![e, .., ..]).iter().copied().collect();
    assert_eq!(masks, env.masks(), "{what}: env {e} masks");
    for a in 0..na {
        assert_eq!(batch.active()[[e, a]], env.active(a), "{what}: env {e} agent {a} active");
    }
}

fn assert_same_step_outputs(batch: &Batch, e: usize, env: &Env, what: &str) {
    for a in 0..env.n_agents() {
        let r = batch.rewards()[[e, a]];
        assert_eq!(r.to_bits(), (env.rewards()[a] as f32).to_bits(), "{what}: env {e} agent {a} reward");
        assert_eq!(batch.terminated()[[e, a]], env.terminated()[a], "{what}: env {e} agent {a} terminated");
        assert_eq!(batch.truncated()[[e, a]], env.truncated()[a], "{what}: env {e} agent {a} truncated");
        let wire = batch.info(e).and_then(|i| i.agents.get(a)).and_then(|i| i.episode.as_ref());
        match (wire, env.infos()[a].episode.as_ref()) {
            (None, None) => {}
            (Some(w), Some(l)) => assert!(same_episode(w, l), "{what}: env {e} agent {a}: {w:?} vs {l:?}"),
            (w, l) => panic!("{what}: env {e} agent {a}: episode {w:?} vs {l:?}"),
        }
    }
}

/// Uniformly random offered actions, read from the reply (both sides then get the same ones).
fn actions(batch: &Batch, rng: &mut ChaCha8Rng) -> Vec<i32> {
    let (masks, active) = (batch.masks(), batch.active());
    let mut out = Vec::new();
    for e in 0..batch.num_envs() {
        for a in 0..batch.num_agents() {
            let offered: Vec<i32> =
                (0..masks.shape()[2]).filter(|&k| masks[[e, a, k]] == 1).map(|k| k as i32).collect();
            out.push(if active[[e, a]] && !offered.is_empty() {
                offered[rng.random_range(0..offered.len())]
            } else {
                0
            });
        }
    }
    out
}

#[test]
fn one_env_next_step_autoreset_matches_in_process() {
    let srv = server(1);
    let mut c = Client::connect(srv.endpoint(), Duration::from_secs(30)).unwrap();
    let seed = 1234;
    let envs = c.make(&MakeOptions::builtin("t-junction-left").seed(seed)).unwrap();
    let mut local = in_process("t-junction-left", &[]);
    assert_eq!(envs.spec, **local.spec(), "the spec is the env's own");

    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    local.reset(seed, None).unwrap();
    assert_same(&batch, 0, &local, "reset");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (mut episode, mut steps, mut done_before) = (0u64, 0, false);
    while episode < 6 {
        let act = actions(&batch, &mut rng);
        batch = c.step(&envs, &act).unwrap();
        steps += 1;
        if done_before {
            // The server's next-step autoreset: this step only resets, to the sequence's next seed.
            episode += 1;
            local.reset(episode_seed(seed, episode), None).unwrap();
            assert_eq!(batch.info(0).unwrap().seed, Some(episode_seed(seed, episode)));
            assert_same(&batch, 0, &local, "autoreset");
            done_before = false;
            continue;
        }
        let act: Vec<i64> = act.iter().map(|&a| a as i64).collect();
        local.step(&act).unwrap();
        let what = format!("episode {episode} step {steps}");
        assert_same(&batch, 0, &local, &what);
        assert_same_step_outputs(&batch, 0, &local, &what);
        done_before = local.done();
    }
    assert!(steps > 12, "6 episodes and their autoreset steps: {steps}");
}

#[test]
fn batched_two_agents_same_step_autoreset_matches_in_process() {
    let srv = server(2);
    let mut c = Client::connect(srv.endpoint(), Duration::from_secs(30)).unwrap();
    let (seed, n) = (77u64, 4usize);
    let opts = MakeOptions::builtin("t-junction-two-egos")
        .num_envs(n as u32)
        .seed(seed)
        .autoreset(Autoreset::SameStep)
        .set("density", Value::Float(0.2));
    let envs = c.make(&opts).unwrap();
    let mut locals: Vec<Env> =
        (0..n).map(|_| in_process("t-junction-two-egos", &[("density", toml::Value::Float(0.2))])).collect();
    let na = locals[0].n_agents();
    let mut batch = c.reset(&envs, &ResetOptions::default()).unwrap();
    let mut episode = vec![0u64; n];
    for (e, env) in locals.iter_mut().enumerate() {
        env.reset(seed + e as u64, None).unwrap();
        assert_same(&batch, e, env, "reset");
    }
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut finished = 0;
    for step in 1..=400 {
        let act = actions(&batch, &mut rng);
        batch = c.step(&envs, &act).unwrap();
        for (e, env) in locals.iter_mut().enumerate() {
            let mine: Vec<i64> = act[e * na..(e + 1) * na].iter().map(|&a| a as i64).collect();
            env.step(&mine).unwrap();
            let what = format!("step {step}");
            assert_same_step_outputs(&batch, e, env, &what);
            if env.done() {
                // Same step: the reply has the final observation beside the new episode's.
                let last = batch.final_observation(e).unwrap().expect("final_obs");
                let bits: Vec<u32> = last.iter().map(|x| x.to_bits()).collect();
                let want: Vec<u32> = env.observations().iter().map(|x| x.to_bits()).collect();
                assert!(bits == want, "{what}: env {e} final observation differs");
                let final_mask = batch.info(e).and_then(|i| i.final_mask.as_ref()).expect("final_mask");
                assert_eq!(final_mask.as_slice(), env.masks());
                episode[e] += 1;
                env.reset(episode_seed(seed + e as u64, episode[e]), None).unwrap();
                finished += 1;
            }
            assert_same(&batch, e, env, &what);
        }
        if finished >= 6 {
            return;
        }
    }
    panic!("only {finished} episodes finished in 400 steps");
}
