//! A headless top-down renderer (tiny-skia, pure Rust): what the agent and the shield see.
//!
//! A frame shows the lanes, road edges and the junction box with its stems; traffic at its
//! true footprints (blue, brake lights red) and each ego's tracked estimates (yellow
//! outlines); each ego (magenta) and its path; and, for each go action of a waiting ego, the
//! inflated footprints the shield checked along that go's plan, green if the action is offered
//! now and red if it is masked. Traffic's predicted regions are an optional layer. The legend
//! (top left, one row per ego) shows the mask: wait, then each go. The world-to-pixel transform
//! is fixed: see [`View`].

pub(crate) mod canvas;
pub mod encode;
pub(crate) mod film;
pub mod layers;
pub mod palette;
pub(crate) mod view;

use crate::env::Env;
use crate::sensing::Sensor;
use crate::shield::{Decision, ShieldPlan};
use crate::world::road::EgoId;
use crate::world::World;
use canvas::Canvas;
pub use film::Film;
pub use view::View;

/// Largest side of a frame, pixels (a 4096² frame is 48 MiB of RGB).
pub(crate) const MAX_SIDE: u32 = 4096;
/// Default frame width, pixels.
pub const DEFAULT_WIDTH: u32 = 600;
/// Default frame height, pixels.
pub const DEFAULT_HEIGHT: u32 = 400;

/// How frames are drawn: size, scale and optional layers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Pixels per metre; None: width / 200 m (the sensing range either way fills the width).
    pub scale: Option<f64>,
    /// Also draw traffic's predicted regions.
    pub traffic_regions: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { width: DEFAULT_WIDTH, height: DEFAULT_HEIGHT, scale: None, traffic_regions: false }
    }
}

impl RenderOptions {
    /// The default options at another frame size.
    pub fn sized(width: u32, height: u32) -> Self {
        Self { width, height, ..Self::default() }
    }

    /// Whether a frame can be drawn with these options.
    pub fn check(&self) -> Result<(), RenderError> {
        let (w, h) = (self.width, self.height);
        if !(1..=MAX_SIDE).contains(&w) || !(1..=MAX_SIDE).contains(&h) {
            return Err(RenderError::Size(w, h));
        }
        match self.scale {
            Some(s) if !(s.is_finite() && s > 0.0) => Err(RenderError::Scale(s)),
            _ => Ok(()),
        }
    }

    /// The view (pixel mapping) these options give.
    pub fn view(&self) -> View {
        let mut v = View::new(self.width, self.height);
        if let Some(s) = self.scale {
            v.scale = s;
        }
        v
    }
}

/// Why frames cannot be drawn with the options given.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RenderError {
    /// Width or height outside 1..=4096 pixels.
    #[error("a frame is 1 to {MAX_SIDE} pixels each way, not {0}×{1}")]
    Size(u32, u32),
    /// Scale not a positive finite number of pixels per metre.
    #[error("scale must be a positive number of pixels per metre, not {0}")]
    Scale(f64),
}

/// One frame: RGB8, row-major, `width · height · 3` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// The pixels, RGB8, row-major.
    pub rgb: Vec<u8>,
}

impl Frame {
    /// The colour of pixel (column `x`, row `y`).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = 3 * (y as usize * self.width as usize + x as usize);
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

/// What a frame is drawn from: borrowed from an env, or put together by hand (tests).
pub struct Scene<'a> {
    pub(crate) world: &'a World,
    /// One per ego: its tracks are drawn, and its traffic regions are predicted from them.
    pub(crate) sensors: &'a [Sensor],
    pub(crate) shield: &'a ShieldPlan,
    /// Per ego, the shield's verdict now; None for an ego that is not in a trial.
    pub decisions: Vec<Option<Decision>>,
}

impl<'a> Scene<'a> {
    /// The env as it is. The verdicts are computed afresh from the world and the tracks, so a
    /// frame taken between decisions (inside a fast-forwarded step) shows what the shield would
    /// say then; at a decision they are exactly the env's masks.
    pub fn of(env: &'a Env) -> Self {
        let decisions = (0..env.world.egos.len())
            .map(|i| {
                let in_trial = i < env.n_agents() && env.active(i);
                in_trial.then(|| env.decide(EgoId(i as u16)))
            })
            .collect();
        Self { world: &env.world, sensors: &env.sensors, shield: &env.shield, decisions }
    }
}

/// Draws a scene.
pub fn render_scene(scene: &Scene, opts: &RenderOptions) -> Result<Frame, RenderError> {
    opts.check()?;
    let (w, h) = (opts.width, opts.height);
    let mut c = Canvas::new(opts.view(), palette::GRASS).ok_or(RenderError::Size(w, h))?;
    layers::road(&mut c, scene);
    layers::paths(&mut c, scene);
    if opts.traffic_regions {
        layers::traffic_regions(&mut c, scene);
    }
    layers::go_regions(&mut c, scene);
    layers::traffic(&mut c, scene);
    layers::tracks(&mut c, scene);
    layers::egos(&mut c, scene);
    layers::legend(&mut c, scene);
    Ok(Frame { width: w, height: h, rgb: c.into_rgb() })
}

/// Draws an env as it is now.
pub fn render(env: &Env, opts: &RenderOptions) -> Result<Frame, RenderError> {
    render_scene(&Scene::of(env), opts)
}
