//! Plays uniformly random *offered* actions (per the shield's mask) against a running server for
//! N episodes and prints the episode summary as one JSON line (the keys of docs/environment.md "Metrics").
//!
//! ```text
//! target/release/junction serve --endpoint tcp://127.0.0.1:5555 &
//! cargo run --release -p junction-client --example random -- --episodes 200 --envs 8
//! ```

use clap::Parser;
use junction_client::{Batch, Client, Episode, MakeOptions, ResetOptions};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(about = "Random offered actions against a junction server")]
struct Args {
    #[arg(long, default_value = "tcp://127.0.0.1:5555")]
    endpoint: String,
    /// Episodes to finish (an episode ends when every agent's trial has).
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Envs in the handle, stepped as one batch.
    #[arg(long, default_value_t = 1)]
    envs: u32,
    /// Env i's first episode seed is seed + i; the policy's random stream uses it too.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seconds to wait for any reply.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
}

/// The episode summary (docs/environment.md "Metrics", as `junction simulate --json`), over agent trials.
#[derive(Debug, Default, Serialize)]
struct Summary {
    episodes: u64,
    successes: u64,
    collisions: u64,
    timeouts: u64,
    /// Over the trials that went (a timeout has no manoeuvre).
    mean_min_distance: f64,
    mean_braking_steps: f64,
    mean_decision_steps: f64,
    /// World steps (warm-up included), summed over finished episodes.
    env_steps: u64,
    seconds: f64,
    env_steps_per_second: f64,
    mean_time_to_go: f64,
    max_delta_at_go: f64,
    mean_return: f64,
    /// Env episodes finished (equals `episodes` for a single-agent scenario).
    env_episodes: u64,
    /// Step requests sent, and decision steps (requests × envs) per second.
    requests: u64,
    decision_steps_per_second: f64,
}

impl Summary {
    fn add(&mut self, m: &Episode) {
        let n = self.episodes as f64;
        let mean = |acc: f64, x: f64| (acc * n + x) / (n + 1.0);
        if m.time_to_go.is_some() {
            // d is the manoeuvre's distance: averaged over the trials that went (as `simulate`).
            let went = (self.successes + self.collisions) as f64;
            self.mean_min_distance = (self.mean_min_distance * went + m.min_distance) / (went + 1.0);
        }
        self.mean_braking_steps = mean(self.mean_braking_steps, m.braking_steps as f64);
        self.mean_decision_steps = mean(self.mean_decision_steps, m.decision_steps as f64);
        self.mean_return = mean(self.mean_return, m.episode_return);
        if let Some(t) = m.time_to_go {
            let went = (self.successes + self.collisions) as f64;
            self.mean_time_to_go = (self.mean_time_to_go * went + t as f64) / (went + 1.0);
        }
        if let Some(d) = m.delta_at_go {
            self.max_delta_at_go = self.max_delta_at_go.max(d);
        }
        self.episodes += 1;
        match m.outcome.as_str() {
            "success" => self.successes += 1,
            "collision" => self.collisions += 1,
            _ => self.timeouts += 1,
        }
    }
}

fn random_offered(batch: &Batch, rng: &mut StdRng) -> Vec<i32> {
    let (masks, active) = (batch.masks(), batch.active());
    let mut actions = Vec::with_capacity(batch.num_envs() * batch.num_agents());
    for e in 0..batch.num_envs() {
        for a in 0..batch.num_agents() {
            let offered: Vec<i32> =
                (0..masks.shape()[2]).filter(|&k| masks[[e, a, k]] == 1).map(|k| k as i32).collect();
            let pick = if active[[e, a]] && !offered.is_empty() {
                offered[rng.random_range(0..offered.len())]
            } else {
                0 // a finished agent's action is ignored
            };
            actions.push(pick);
        }
    }
    actions
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let mut client = Client::connect(&args.endpoint, Duration::from_secs_f64(args.timeout))?;
    let hello = client.hello()?;
    eprintln!("connected to {} ({}, protocol {})", args.endpoint, hello.server, hello.protocol);
    let opts = MakeOptions::builtin(&args.scenario).num_envs(args.envs).seed(args.seed);
    let envs = client.make(&opts)?;
    let mut rng = StdRng::seed_from_u64(args.seed);
    let mut summary = Summary::default();
    // Trials of each env's running episode: counted only once that episode is finished, so
    // the summary covers exactly `--episodes` whole episodes.
    let mut pending: Vec<Vec<Episode>> = vec![Vec::new(); envs.num_envs as usize];
    let t0 = Instant::now();
    let mut batch = client.reset(&envs, &ResetOptions::default())?;
    while summary.env_episodes < args.episodes {
        // Next-step autoreset: an env that finished is reset by this step, its action ignored.
        let finished_before: Vec<bool> = (0..batch.num_envs()).map(|e| batch.env_done(e)).collect();
        batch = client.step(&envs, &random_offered(&batch, &mut rng))?;
        summary.requests += 1;
        for info in batch.infos() {
            let e = info.env as usize;
            if finished_before[e] {
                continue;
            }
            pending[e].extend(info.agents.iter().filter_map(|a| a.episode.clone()));
        }
        for (e, trials) in pending.iter_mut().enumerate() {
            if finished_before[e] || !batch.env_done(e) || summary.env_episodes >= args.episodes {
                continue;
            }
            summary.env_steps += trials.iter().map(|t| t.env_steps).max().unwrap_or(0);
            trials.drain(..).for_each(|t| summary.add(&t));
            summary.env_episodes += 1;
        }
    }
    summary.seconds = t0.elapsed().as_secs_f64();
    summary.env_steps_per_second = summary.env_steps as f64 / summary.seconds;
    summary.decision_steps_per_second = (summary.requests * envs.num_envs as u64) as f64 / summary.seconds;
    client.close(envs)?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
