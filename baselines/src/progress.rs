//! Running outcome rates for the progress bar (or, without a terminal, periodic lines).

use junction::env::Outcome;
use std::collections::VecDeque;
use std::io::IsTerminal;

/// The last `window` outcomes and their rates.
pub struct Rates {
    window: usize,
    recent: VecDeque<Outcome>,
}

impl Rates {
    pub fn new(window: usize) -> Self {
        Self { window, recent: VecDeque::with_capacity(window) }
    }

    pub fn push(&mut self, o: Outcome) {
        if self.recent.len() == self.window {
            self.recent.pop_front();
        }
        self.recent.push_back(o);
    }

    /// (success, collision, timeout) fractions over the window.
    pub fn rates(&self) -> (f64, f64, f64) {
        let n = self.recent.len().max(1) as f64;
        let count = |o: Outcome| self.recent.iter().filter(|&&x| x == o).count() as f64 / n;
        (count(Outcome::Success), count(Outcome::Collision), count(Outcome::Timeout))
    }
}

/// A bar on a terminal; elsewhere a plain line on stderr every `every` episodes.
pub struct Bar {
    bar: Option<indicatif::ProgressBar>,
    every: u64,
}

impl Bar {
    pub fn new(total: u64, done: u64, every: u64, quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let style =
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} {per_sec} eta {eta}")
                    .expect("valid template");
            let b = indicatif::ProgressBar::new(total).with_style(style);
            b.set_position(done);
            b
        });
        Self { bar, every: if quiet { 0 } else { every } }
    }

    pub fn update(&self, episode: u64, msg: String) {
        match &self.bar {
            Some(b) => {
                b.set_position(episode);
                b.set_message(msg);
            }
            None if self.every > 0 && episode.is_multiple_of(self.every) => {
                eprintln!("episode {episode}: {msg}")
            }
            None => {}
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}
