//! Q networks: a convolutional net over the lane grid after Isele et al. (ICRA 2018), or an MLP.

use crate::config::{NetConfig, NetKind};
use crate::layout::ObsLayout;
use anyhow::{bail, Result};
use tch::nn::{self, Module};
use tch::Tensor;

/// Maps observations [B, obs_len] to Q values [B, n_actions].
#[derive(Debug)]
pub struct QNet {
    layout: ObsLayout,
    convs: Vec<nn::Conv2D>,
    hidden: Vec<nn::Linear>,
    head: nn::Linear,
}

impl QNet {
    /// Builds the net's variables under `p` (the same names every time, so a VarStore of one
    /// net loads into another).
    pub fn new(p: &nn::Path, cfg: &NetConfig, layout: ObsLayout) -> Result<Self> {
        let mut convs = Vec::new();
        let mut features = layout.obs_len as i64;
        if cfg.kind == NetKind::Conv {
            let (mut ch, mut h, mut w) = (layout.channels as i64, layout.lanes as i64, layout.bins as i64);
            for (i, c) in cfg.conv.iter().enumerate() {
                if c.height > h || c.width > w {
                    bail!("net.conv[{i}]: kernel {}×{} is larger than its input {h}×{w}", c.height, c.width);
                }
                let conf = nn::ConvConfigND::<[i64; 2]> { stride: [1, c.stride], ..Default::default() };
                convs.push(nn::conv(p / format!("conv{i}"), ch, c.channels, [c.height, c.width], conf));
                (ch, h, w) = (c.channels, h - c.height + 1, (w - c.width) / c.stride + 1);
            }
            features = ch * h * w + layout.ego_len as i64;
        }
        let mut hidden = Vec::new();
        for (i, &width) in cfg.hidden.iter().enumerate() {
            hidden.push(nn::linear(p / format!("fc{i}"), features, width, Default::default()));
            features = width;
        }
        let head = nn::linear(p / "head", features, layout.n_actions as i64, Default::default());
        Ok(Self { layout, convs, hidden, head })
    }

    pub fn layout(&self) -> &ObsLayout {
        &self.layout
    }
}

impl Module for QNet {
    fn forward(&self, obs: &Tensor) -> Tensor {
        let l = &self.layout;
        let mut x = if self.convs.is_empty() {
            obs.shallow_clone()
        } else {
            let b = obs.size()[0];
            // [B, lanes, bins, channels] → [B, channels, lanes, bins]
            let mut g = obs
                .narrow(1, l.grid_offset as i64, l.grid_len() as i64)
                .view([b, l.lanes as i64, l.bins as i64, l.channels as i64])
                .permute([0, 3, 1, 2]);
            for c in &self.convs {
                g = c.forward(&g).leaky_relu();
            }
            let ego = obs.narrow(1, l.ego_offset as i64, l.ego_len as i64);
            Tensor::cat(&[g.flatten(1, -1), ego], 1)
        };
        for h in &self.hidden {
            x = h.forward(&x).leaky_relu();
        }
        self.head.forward(&x)
    }
}
