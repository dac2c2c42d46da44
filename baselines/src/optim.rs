//! RMSProp (the paper's optimiser) with gradient-norm clipping, written out over tensors so its
//! state can be saved with a checkpoint and a resumed run continues exactly. Same update as
//! `torch.optim.RMSprop`: v ← αv + (1−α)g²; with `centered` also ḡ ← αḡ + (1−α)g and
//! v − ḡ² in place of v; step g/(√v + ε), through a momentum buffer when momentum > 0.

use crate::config::OptimConfig;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{nn::VarStore, Kind, Tensor};

/// A state tensor's name in the saved file (libtorch's archive rewrites '.' in names).
pub(crate) fn key(what: &str, param: &str) -> String {
    format!("{what}__{}", param.replace(['.', '|'], "_"))
}

pub struct RmsProp {
    cfg: OptimConfig,
    /// Trainable variables by name (sorted, so the order never depends on a hash map).
    params: Vec<(String, Tensor)>,
    square_avg: Vec<Tensor>,
    grad_avg: Vec<Tensor>,
    momentum_buf: Vec<Tensor>,
}

impl RmsProp {
    pub fn new(vs: &VarStore, cfg: OptimConfig) -> Self {
        let mut params: Vec<(String, Tensor)> =
            vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = || params.iter().map(|(_, p)| p.zeros_like()).collect::<Vec<_>>();
        Self { cfg, square_avg: zeros(), grad_avg: zeros(), momentum_buf: zeros(), params }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales the gradients so their joint L2 norm is at most `max`; returns the norm before.
    fn clip_grad_norm(&mut self, max: f64) -> f64 {
        let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).filter(|g| g.defined()).collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.square().sum(Kind::Float)).collect();
        let total = f64::try_from(Tensor::stack(&norms, 0).sum(Kind::Float).sqrt()).unwrap_or(f64::NAN);
        let coef = max / (total + 1e-6);
        if coef < 1.0 {
            for mut g in grads {
                let _ = g.g_mul_scalar_(coef);
            }
        }
        total
    }

    /// One update from the gradients in place.
    pub fn step(&mut self) {
        tch::no_grad(|| {
            let c = self.cfg;
            if c.grad_clip_norm > 0.0 {
                self.clip_grad_norm(c.grad_clip_norm);
            }
            for (k, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let sq = &mut self.square_avg[k];
                let _ = sq.g_mul_scalar_(c.alpha);
                let _ = sq.g_add_(&(g.square() * (1.0 - c.alpha)));
                let var = if c.centered {
                    let ga = &mut self.grad_avg[k];
                    let _ = ga.g_mul_scalar_(c.alpha);
                    let _ = ga.g_add_(&(&g * (1.0 - c.alpha)));
                    &*sq - ga.square()
                } else {
                    sq.shallow_clone()
                };
                let step = g / (var.sqrt() + c.eps);
                if c.momentum > 0.0 {
                    let buf = &mut self.momentum_buf[k];
                    let _ = buf.g_mul_scalar_(c.momentum);
                    let _ = buf.g_add_(&step);
                    let _ = p.g_sub_(&(&*buf * c.lr));
                } else {
                    let _ = p.g_sub_(&(step * c.lr));
                }
            }
        });
    }

    /// Saves the running averages.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut named: Vec<(String, &Tensor)> = Vec::new();
        for (k, (name, _)) in self.params.iter().enumerate() {
            named.push((key("square_avg", name), &self.square_avg[k]));
            named.push((key("grad_avg", name), &self.grad_avg[k]));
            named.push((key("momentum", name), &self.momentum_buf[k]));
        }
        Tensor::save_multi(&named, path).with_context(|| format!("saving {}", path.display()))?;
        Ok(())
    }

    /// Loads the running averages saved for the same net.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let saved = Tensor::load_multi(path).with_context(|| format!("loading {}", path.display()))?;
        let find = |key: String| -> Result<&Tensor> {
            match saved.iter().find(|(n, _)| *n == key) {
                Some((_, t)) => Ok(t),
                None => bail!("{}: no '{key}'", path.display()),
            }
        };
        for (k, (name, _)) in self.params.iter().enumerate() {
            let pairs = [
                (&mut self.square_avg[k], key("square_avg", name)),
                (&mut self.grad_avg[k], key("grad_avg", name)),
                (&mut self.momentum_buf[k], key("momentum", name)),
            ];
            for (dst, key) in pairs {
                let src = find(key)?;
                if src.size() != dst.size() {
                    bail!("{}: optimiser state of another net", path.display());
                }
                tch::no_grad(|| dst.copy_(src));
            }
        }
        Ok(())
    }
}
