//! Round-trip latency and batched throughput of the Rust client against a junction server.
//!
//! Latency: one env, wait actions, each `step` timed alone (median, p99). Steps whose reply is a
//! next-step autoreset (a new episode's warm-up runs inside them) are reported apart. `hello`
//! round trips give the transport-only floor. Throughput: wait actions at 1, 16, 64, 256 envs for
//! `--seconds` each, autoresets included (as in training); env steps = requests × envs.
//!
//! ```text
//! cargo build --release -p junction -p junction-client --examples
//! target/release/examples/bench                  # spawns target/release/junction serve
//! target/release/examples/bench --endpoint tcp://127.0.0.1:5555
//! ```

use clap::Parser;
use junction_client::local::{find_binary, LocalServer};
use junction_client::{Client, MakeOptions, ResetOptions};
use serde::Serialize;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(about = "Latency and throughput of the Rust client")]
struct Args {
    /// A running server; without it one is spawned on a free port.
    #[arg(long)]
    endpoint: Option<String>,
    /// Worker threads of a spawned server (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Timed one-env steps for the latency figures.
    #[arg(long, default_value_t = 5000)]
    latency_steps: usize,
    /// Seconds per batch size for throughput.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    #[arg(long, value_delimiter = ',', default_value = "1,16,64,256")]
    envs: Vec<u32>,
}

#[derive(Serialize)]
struct Latency {
    samples: usize,
    median_us: f64,
    p99_us: f64,
    mean_us: f64,
}

impl Latency {
    fn of(mut us: Vec<f64>) -> Self {
        if us.is_empty() {
            return Latency { samples: 0, median_us: 0.0, p99_us: 0.0, mean_us: 0.0 };
        }
        us.sort_by(f64::total_cmp);
        let at = |q: f64| us[((us.len() as f64 - 1.0) * q).round() as usize];
        let mean = us.iter().sum::<f64>() / us.len() as f64;
        Latency { samples: us.len(), median_us: at(0.5), p99_us: at(0.99), mean_us: mean }
    }
}

#[derive(Serialize)]
struct Throughput {
    envs: u32,
    requests: u64,
    seconds: f64,
    requests_per_second: f64,
    env_steps_per_second: f64,
    /// Array bytes of the replies per second (observations dominate; MessagePack framing and infos
    /// not counted).
    reply_mb_per_second: f64,
}

#[derive(Serialize)]
struct Report {
    scenario: String,
    server_threads: u32,
    zero_copy: bool,
    hello_latency: Latency,
    step_latency: Latency,
    autoreset_step_latency: Latency,
    throughput: Vec<Throughput>,
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let _server; // kept alive for the whole run when spawned
    let endpoint = match &args.endpoint {
        Some(e) => e.clone(),
        None => {
            let bin = find_binary().ok_or("no server binary: cargo build --release -p junction")?;
            let threads =
                args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let s = LocalServer::start(&bin, threads, Duration::from_secs(30))?;
            let e = s.endpoint().to_string();
            _server = s;
            e
        }
    };
    let mut c = Client::connect(&endpoint, Duration::from_secs(60))?;
    let hello = c.hello()?;

    // Transport floor: hello carries no env work.
    for _ in 0..200 {
        c.hello()?;
    }
    let mut hello_us = Vec::with_capacity(args.latency_steps);
    for _ in 0..args.latency_steps {
        let t = Instant::now();
        c.hello()?;
        hello_us.push(us(t.elapsed()));
    }

    // One env, wait actions.
    let envs = c.make(&MakeOptions::builtin(&args.scenario).seed(1))?;
    let wait = vec![0; envs.action_count()];
    let zero_copy = c.reset(&envs, &ResetOptions::default())?.zero_copy();
    for _ in 0..200 {
        c.step(&envs, &wait)?;
    }
    let (mut step_us, mut reset_us) = (Vec::new(), Vec::new());
    for _ in 0..args.latency_steps {
        let t = Instant::now();
        let batch = c.step(&envs, &wait)?;
        let dt = us(t.elapsed());
        if batch.info(0).is_some_and(|i| i.reset) {
            reset_us.push(dt);
        } else {
            step_us.push(dt);
        }
    }
    c.close(envs)?;

    let mut throughput = Vec::new();
    for &n in &args.envs {
        let envs = c.make(&MakeOptions::builtin(&args.scenario).num_envs(n).seed(1000))?;
        let wait = vec![0; envs.action_count()];
        c.reset(&envs, &ResetOptions::default())?;
        let warm = Instant::now();
        while warm.elapsed().as_secs_f64() < args.seconds.min(1.0) {
            c.step(&envs, &wait)?;
        }
        let (mut requests, mut bytes) = (0u64, 0usize);
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < args.seconds {
            let b = c.step(&envs, &wait)?;
            bytes += b.observations().len() * 4 + b.masks().len() + b.rewards().len() * 7;
            requests += 1;
        }
        let secs = t0.elapsed().as_secs_f64();
        throughput.push(Throughput {
            envs: n,
            requests,
            seconds: secs,
            requests_per_second: requests as f64 / secs,
            env_steps_per_second: (requests * n as u64) as f64 / secs,
            reply_mb_per_second: bytes as f64 / secs / 1e6,
        });
        c.close(envs)?;
    }

    let report = Report {
        scenario: args.scenario.clone(),
        server_threads: hello.threads,
        zero_copy,
        hello_latency: Latency::of(hello_us),
        step_latency: Latency::of(step_us),
        autoreset_step_latency: Latency::of(reset_us),
        throughput,
    };
    println!(
        "Rust client against {endpoint} ({}, {} threads), scenario {}",
        hello.server, hello.threads, report.scenario
    );
    println!("| round trip (1 env) | samples | median µs | p99 µs | mean µs |");
    println!("| --- | ---: | ---: | ---: | ---: |");
    for (name, l) in [
        ("hello", &report.hello_latency),
        ("step (wait)", &report.step_latency),
        ("step that autoresets", &report.autoreset_step_latency),
    ] {
        println!("| {name} | {} | {:.1} | {:.1} | {:.1} |", l.samples, l.median_us, l.p99_us, l.mean_us);
    }
    println!();
    println!("| envs | requests/s | env steps/s | reply MB/s |");
    println!("| ---: | ---: | ---: | ---: |");
    for t in &report.throughput {
        println!(
            "| {} | {:.0} | {:.0} | {:.1} |",
            t.envs, t.requests_per_second, t.env_steps_per_second, t.reply_mb_per_second
        );
    }
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
