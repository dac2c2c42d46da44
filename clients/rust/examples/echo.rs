//! Round trips of `{cmd: "echo", size: N}` to a `junction echo` server through `junction-client`:
//! the transport floor beside `bench.rs`, used by bench/suite.py (`make bench`).
//!
//! ```text
//! target/release/examples/echo ENDPOINT SIZE[,SIZE…] COUNT
//! ```
//!
//! Prints one JSON object: per size, median, p99 and mean µs over COUNT timed round trips (after
//! COUNT / 10 untimed ones).

use junction_client::Client;
use std::time::{Duration, Instant};

/// `{"cmd": "echo", "size": size}` in MessagePack.
fn request(size: u32) -> Vec<u8> {
    let mut m =
        vec![0x82, 0xa3, b'c', b'm', b'd', 0xa4, b'e', b'c', b'h', b'o', 0xa4, b's', b'i', b'z', b'e', 0xce];
    m.extend_from_slice(&size.to_be_bytes());
    m
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 4 {
        return Err("usage: echo ENDPOINT SIZE[,SIZE...] COUNT".into());
    }
    let sizes: Vec<u32> = args[2].split(',').map(str::parse).collect::<Result<_, _>>()?;
    let count: usize = args[3].parse()?;
    let mut c = Client::connect(&args[1], Duration::from_secs(30))?;
    let mut rows = Vec::new();
    for size in sizes {
        let req = request(size);
        for _ in 0..count / 10 + 1 {
            c.raw(&req)?;
        }
        let mut us = Vec::with_capacity(count);
        for _ in 0..count {
            let t = Instant::now();
            let reply = c.raw(&req)?;
            std::hint::black_box(&reply);
            us.push(t.elapsed().as_secs_f64() * 1e6);
        }
        us.sort_by(f64::total_cmp);
        let at = |q: f64| us[((us.len() as f64 - 1.0) * q).round() as usize];
        let mean = us.iter().sum::<f64>() / us.len() as f64;
        rows.push(format!(
            "{{\"size\":{size},\"samples\":{count},\"median_us\":{:.3},\"p99_us\":{:.3},\"mean_us\":{mean:.3}}}",
            at(0.5),
            at(0.99)
        ));
    }
    println!("{{\"rows\":[{}]}}", rows.join(","));
    Ok(())
}
