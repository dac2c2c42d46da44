//! Per-net cost of a Double-DQN gradient step: today's per-net [`Agent`] beside a
//! [`Population`] of P nets, on replay batches of random observations (bench/measure.py's
//! training section runs this). One JSON object on stdout.
//!
//! `cargo run --release -p junction-baselines --example learner_bench -- [--steps N] [--sizes 1,12,48] [--device cpu|cuda]`

use anyhow::Result;
use junction::env::Env;
use junction::scenario::Scenario;
use junction_baselines::agent::Agent;
use junction_baselines::config::DqnConfig;
use junction_baselines::layout::ObsLayout;
use junction_baselines::population::Population;
use junction_baselines::replay::{BatchBuf, Replay, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// CPU time of this thread, s: on a machine other builds share, wall time measures the load.
fn cpu_seconds() -> f64 {
    let mut ts = libc_timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the pointer it is given.
    unsafe {
        clock_gettime(3 /* CLOCK_THREAD_CPUTIME_ID */, &mut ts)
    };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

#[repr(C)]
struct libc_timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, ts: *mut libc_timespec) -> i32;
}

/// Wall and thread-CPU milliseconds per call of `f`, over `n` calls.
fn time(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64)> {
    let (t, c) = (Instant::now(), cpu_seconds());
    for _ in 0..n {
        f()?;
    }
    Ok((t.elapsed().as_secs_f64() * 1e3 / n as f64, (cpu_seconds() - c) * 1e3 / n as f64))
}

fn filled_replay(layout: &ObsLayout, n: usize, rng: &mut ChaCha8Rng) -> Replay {
    let mut r = Replay::new(n, layout.obs_len, layout.n_actions);
    for _ in 0..n {
        let obs: Vec<f32> = (0..layout.obs_len).map(|_| rng.random::<f32>()).collect();
        let next: Vec<f32> = (0..layout.obs_len).map(|_| rng.random::<f32>()).collect();
        let mask: Vec<u8> = (0..layout.n_actions).map(|a| u8::from(a == 0 || rng.random_bool(0.5))).collect();
        let action = rng.random_range(0..layout.n_actions);
        let terminal = rng.random_bool(0.3);
        r.push(&Transition {
            obs: &obs,
            action,
            reward: rng.random::<f32>() - 0.5,
            next_obs: &next,
            next_mask: &mask,
            terminal,
        });
    }
    r
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let steps: usize = flag("--steps").map_or(Ok(400), |s| s.parse())?;
    // 0 leaves today's trainer out (to profile a population alone).
    let agent_steps: usize = flag("--agent-steps").map_or(Ok(steps), |s| s.parse())?;
    let sizes: Vec<usize> = flag("--sizes")
        .unwrap_or_else(|| "1,12,48".into())
        .split(',')
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let device =
        junction_baselines::population::parse_device(&flag("--device").unwrap_or_else(|| "cpu".into()))?;
    tch::set_num_threads(1);
    tch::set_num_interop_threads(1);
    let env = Env::new(Scenario::load("t-junction-left")?)?;
    let layout = ObsLayout::from_spec(env.spec())?;
    let config = DqnConfig::reference();
    let bs = config.dqn.batch_size;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let replay = filled_replay(&layout, 5000, &mut rng);

    // Today's per-net trainer: Agent::learn on a sampled batch (sampling included, as in train).
    let mut agent = Agent::new(config.clone(), layout, 1)?;
    for _ in 0..20.min(agent_steps) {
        agent.learn(&replay.sample(bs, &mut rng));
    }
    let (agent_wall, agent_ms) = time(agent_steps.max(1), || {
        agent.learn(&replay.sample(bs, &mut rng));
        Ok(())
    })?;

    let mut rows = Vec::new();
    for &p in &sizes {
        let seeds: Vec<u64> = (1..=p as u64).collect();
        let mut pop = Population::new(config.clone(), layout, &seeds, device)?;
        let nets: Vec<usize> = (0..p).collect();
        let mut buf = BatchBuf::default();
        let mut step = |pop: &mut Population, rng: &mut ChaCha8Rng| -> Result<()> {
            buf.clear();
            for _ in 0..p {
                replay.sample_into(bs, rng, &mut buf);
            }
            pop.learn(&nets, &buf.tensors(p, bs, layout.obs_len, layout.n_actions))?;
            Ok(())
        };
        for _ in 0..10 {
            step(&mut pop, &mut rng)?;
        }
        let n = (steps * 4 / p.max(4)).max(20);
        let (wall, ms) = time(n, || step(&mut pop, &mut rng))?;
        // Acting: one forward of all P nets on one observation each.
        let obs =
            tch::Tensor::rand([p as i64, 1, layout.obs_len as i64], (tch::Kind::Float, tch::Device::Cpu));
        let (_, act_ms) = time(n, || {
            let _ = pop.q_values(&obs);
            Ok(())
        })?;
        rows.push(serde_json::json!({
            "population": p, "population_step_ms": ms, "population_step_wall_ms": wall, "per_net_step_ms": ms / p as f64,
            "speedup_vs_agent": agent_ms / (ms / p as f64), "act_forward_ms": act_ms, "steps": n,
        }));
    }
    println!(
        "{}",
        serde_json::json!({
            "device": format!("{device:?}"), "batch_size": bs, "agent_step_ms": agent_ms, "agent_step_wall_ms": agent_wall, "timing": "thread CPU time (wall beside it)", "agent_steps": agent_steps,
            "params_per_net": Population::new(config, layout, &[1], tch::Device::Cpu)?.params_per_net(),
            "populations": rows,
        })
    );
    Ok(())
}
