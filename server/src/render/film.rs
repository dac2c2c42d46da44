//! Frames of an episode as it is played: one per decision step, or one per simulation step.

use super::{render, Frame, RenderError, RenderOptions};
use crate::env::Env;
use crate::env::Moment;

/// Watches an episode (through [`crate::study::play::play_episode_with`] or
/// [`crate::recording::replay`]) and hands each frame to `sink` in order, so an animation is
/// written as it is played rather than held in memory.
pub struct Film<F: FnMut(&Frame)> {
    opts: RenderOptions,
    every_step: bool,
    /// The newest frame, held back because the decision that ends a step may redraw it.
    pending: Option<Frame>,
    sink: F,
    frames: usize,
}

impl<F: FnMut(&Frame)> Film<F> {
    /// `every_step`: a frame per world step (smooth video, a fast-forwarded go included);
    /// otherwise a frame per decision step (the reset, then after each step).
    pub fn new(opts: RenderOptions, every_step: bool, sink: F) -> Result<Self, RenderError> {
        opts.check()?;
        Ok(Self { opts, every_step, pending: None, sink, frames: 0 })
    }

    fn draw(&self, env: &Env) -> Frame {
        render(env, &self.opts).expect("options were checked")
    }

    fn flush(&mut self) {
        if let Some(f) = self.pending.take() {
            (self.sink)(&f);
            self.frames += 1;
        }
    }

    /// Renders what the env shows at `moment` and hands the finished frames to the sink (a `play_episode_with` or `replay` observer).
    pub fn observe(&mut self, env: &Env, moment: Moment<'_>) {
        match moment {
            Moment::Reset => {
                self.flush();
                self.pending = Some(self.draw(env));
            }
            Moment::World if self.every_step => {
                self.flush();
                self.pending = Some(self.draw(env));
            }
            Moment::World => {}
            // The step's last world step, now with its decisions: it replaces that frame.
            Moment::Decision { .. } => {
                if !self.every_step {
                    self.flush();
                }
                self.pending = Some(self.draw(env));
            }
        }
    }

    /// Hands over the last frame; returns how many frames there were.
    pub fn finish(mut self) -> usize {
        self.flush();
        self.frames
    }
}
