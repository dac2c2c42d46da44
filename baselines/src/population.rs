//! A population of DQN learners in one batched graph: P nets of one architecture, each net's
//! parameters one row of a [P, N] tensor, so that one forward gives every net's Q values and one
//! Double-DQN gradient step updates every learning net at once.
//!
//! Convolutions are im2col (`unfold`) + `baddbmm` over the population dimension, the fully
//! connected layers `baddbmm`: each net's arithmetic is its own slice of a batched GEMM, and
//! libtorch's CPU `bmm` computes a slice the same whatever the other slices are (measured:
//! `baselines/tests/population.rs`). RMSProp runs on the learning nets' rows, element by element
//! as [`crate::optim::RmsProp`] does, and the gradient norm of the clip is summed per net on the
//! host in f64, so no reduction's shape depends on the population's size.
//!
//! Each net's rows start as [`crate::agent::Agent::new`]'s weights for its seed, and a net's
//! checkpoint is written in the per-net format (`online.ot`, `target.ot`, `optim.ot`), so `eval`
//! and `train --resume` read it as they read a net trained alone.

use crate::agent::{init_net, td_target, ONLINE_FILE, OPTIM_FILE, TARGET_FILE};
use crate::config::{DqnConfig, NetKind};
use crate::layout::ObsLayout;
use crate::optim::key;
use crate::replay::Batch;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{Device, Kind, Reduction, Tensor};

/// `--device`: `cpu`, or `cuda` when this libtorch build sees a CUDA device (a clear error
/// otherwise: nothing depends on a GPU).
pub fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => bail!(
            "--device cuda: no CUDA device is visible to this libtorch build (a CPU build, or no GPU); \
             use --device cpu"
        ),
        other => bail!("--device must be cpu or cuda, not '{other}'"),
    }
}

/// One parameter's place in a net's row.
#[derive(Debug, Clone)]
struct Param {
    name: String,
    shape: Vec<i64>,
    offset: i64,
    numel: i64,
}

/// One convolution as the batched forward needs it.
#[derive(Debug, Clone, Copy)]
struct Conv {
    kh: i64,
    kw: i64,
    stride: i64,
    out: i64,
}

/// P nets' weights, their targets and RMSProp state, one row per net.
pub struct Population {
    pub config: DqnConfig,
    pub layout: ObsLayout,
    convs: Vec<Conv>,
    fcs: usize,
    params: Vec<Param>,
    /// Parameters per net.
    n: i64,
    online: Tensor,
    target: Tensor,
    square_avg: Tensor,
    grad_avg: Tensor,
    momentum_buf: Tensor,
    /// Gradient steps taken by each net (its target is copied every `dqn.target_update`).
    pub gradient_steps: Vec<u64>,
    device: Device,
}

/// The variables of a [`crate::net::QNet`] in the order the forward uses them.
fn param_names(config: &DqnConfig) -> Vec<String> {
    let mut names = Vec::new();
    if config.net.kind == NetKind::Conv {
        for i in 0..config.net.conv.len() {
            names.push(format!("conv{i}.weight"));
            names.push(format!("conv{i}.bias"));
        }
    }
    for i in 0..config.net.hidden.len() {
        names.push(format!("fc{i}.weight"));
        names.push(format!("fc{i}.bias"));
    }
    names.push("head.weight".into());
    names.push("head.bias".into());
    names
}

impl Population {
    /// One net per seed, each initialised exactly as [`crate::agent::Agent::new`] initialises a
    /// net with that seed; the targets equal the online nets.
    pub fn new(config: DqnConfig, layout: ObsLayout, seeds: &[u64], device: Device) -> Result<Self> {
        if seeds.is_empty() {
            bail!("a population needs at least one net");
        }
        let names = param_names(&config);
        let mut rows = Vec::with_capacity(seeds.len());
        let mut params = Vec::new();
        for &seed in seeds {
            let (vs, _) = init_net(&config, layout, seed)?;
            let vars = vs.variables();
            let mut parts = Vec::with_capacity(names.len());
            let mut offset = 0;
            for name in &names {
                let Some(t) = vars.get(name) else { bail!("the net has no variable '{name}'") };
                if params.len() < names.len() {
                    params.push(Param {
                        name: name.clone(),
                        shape: t.size(),
                        offset,
                        numel: t.numel() as i64,
                    });
                }
                offset += t.numel() as i64;
                parts.push(t.detach().flatten(0, -1));
            }
            if vars.len() != names.len() {
                bail!("the net has variables the population does not know: {:?}", vars.keys());
            }
            rows.push(Tensor::cat(&parts, 0));
        }
        let n = params.iter().map(|p| p.numel).sum();
        let online = Tensor::stack(&rows, 0).to_device(device);
        let convs = if config.net.kind == NetKind::Conv {
            config
                .net
                .conv
                .iter()
                .map(|c| Conv { kh: c.height, kw: c.width, stride: c.stride, out: c.channels })
                .collect()
        } else {
            Vec::new()
        };
        let fcs = config.net.hidden.len() + 1;
        let zeros = || online.zeros_like();
        Ok(Self {
            convs,
            fcs,
            n,
            target: online.copy(),
            square_avg: zeros(),
            grad_avg: zeros(),
            momentum_buf: zeros(),
            online,
            params,
            gradient_steps: vec![0; seeds.len()],
            config,
            layout,
            device,
        })
    }

    /// Nets in the population.
    pub fn len(&self) -> usize {
        self.gradient_steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.gradient_steps.is_empty()
    }

    /// Parameters per net.
    pub fn params_per_net(&self) -> i64 {
        self.n
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// Views of `rows` ([k, N]) as each parameter's [k, …shape].
    fn views(&self, rows: &Tensor) -> Vec<Tensor> {
        let k = rows.size()[0];
        self.params
            .iter()
            .map(|p| {
                let mut shape = vec![k];
                shape.extend(&p.shape);
                rows.narrow(1, p.offset, p.numel).view(shape.as_slice())
            })
            .collect()
    }

    /// Q values [k, B, A] of k nets (their parameter views `w`) on their observations [k, B, L].
    fn forward(&self, w: &[Tensor], x: &Tensor) -> Tensor {
        let (k, b) = (x.size()[0], x.size()[1]);
        let l = &self.layout;
        let mut j = 0;
        let mut h = if self.convs.is_empty() {
            x.shallow_clone()
        } else {
            // The grid channels-last, [k·B, lanes, bins, channels], as the observation stores it.
            let (mut hh, mut ww, mut ch) = (l.lanes as i64, l.bins as i64, l.channels as i64);
            let mut g = x.narrow(2, l.grid_offset as i64, l.grid_len() as i64).reshape([k * b, hh, ww, ch]);
            for c in &self.convs {
                let (h2, w2) = (hh - c.kh + 1, (ww - c.kw) / c.stride + 1);
                // Patches [k·B, h2, w2, ch, kh, kw]: the (channel, row, column) order of torch's
                // weight [out, ch, kh, kw], so the weight is used as it is stored.
                let cols = g.unfold(1, c.kh, 1).unfold(2, c.kw, c.stride).reshape([
                    k,
                    b * h2 * w2,
                    ch * c.kh * c.kw,
                ]);
                let wt = w[j].view([k, c.out, ch * c.kh * c.kw]).transpose(1, 2);
                g = w[j + 1].unsqueeze(1).baddbmm(&cols, &wt, 1, 1).leaky_relu().view([k * b, h2, w2, c.out]);
                j += 2;
                (hh, ww, ch) = (h2, w2, c.out);
            }
            // Flattened channel-major, as QNet flattens [B, channels, lanes, bins].
            let flat = g.permute([0, 3, 1, 2]).reshape([k, b, ch * hh * ww]);
            Tensor::cat(&[flat, x.narrow(2, l.ego_offset as i64, l.ego_len as i64)], 2)
        };
        for i in 0..self.fcs {
            h = w[j + 1].unsqueeze(1).baddbmm(&h, &w[j].transpose(1, 2), 1, 1);
            if i + 1 < self.fcs {
                h = h.leaky_relu();
            }
            j += 2;
        }
        h
    }

    /// Every net's Q values [P, n, A] on its own observations [P, n, L] (no gradient).
    pub fn q_values(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.forward(&self.views(&self.online), &obs.to_device(self.device)))
    }

    /// One Double-DQN gradient step for each net in `nets` (distinct indices) on its batch of
    /// `b` ([k, B, …], net `nets[i]`'s batch at index i); returns each net's mean Huber loss.
    /// A net's step is the same arithmetic whichever other nets learn with it.
    pub fn learn(&mut self, nets: &[usize], b: &Batch) -> Result<Vec<f64>> {
        let k = nets.len() as i64;
        if k == 0 {
            return Ok(Vec::new());
        }
        let d = self.config.dqn;
        let dev = self.device;
        let idx = Tensor::from_slice(&nets.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(dev);
        let (obs, next_obs) = (b.obs.to_device(dev), b.next_obs.to_device(dev));
        let (wo, wt) =
            tch::no_grad(|| (self.online.index_select(0, &idx), self.target.index_select(0, &idx)));
        let target = tch::no_grad(|| {
            let (mask, reward, term) =
                (b.next_mask.to_device(dev), b.reward.to_device(dev), b.terminal.to_device(dev));
            if d.double {
                // Online and target nets on s′ in one forward: 2k nets.
                let both = Tensor::cat(&[&wo, &wt], 0);
                let q2 = self.forward(&self.views(&both), &Tensor::cat(&[&next_obs, &next_obs], 0));
                td_target(&q2.narrow(0, k, k), Some(&q2.narrow(0, 0, k)), &mask, &reward, &term, d.gamma)
            } else {
                let qt = self.forward(&self.views(&wt), &next_obs);
                td_target(&qt, None, &mask, &reward, &term, d.gamma)
            }
        });
        // One leaf per parameter (views of the selected rows): their gradients are then the
        // parameters' own, not k·N-sized sums of zero-padded pieces.
        let leaves: Vec<Tensor> =
            self.views(&wo).iter().map(|v| v.detach().set_requires_grad(true)).collect();
        let q_all = self.forward(&leaves, &obs);
        let q = q_all.gather(2, &b.action.to_device(dev).unsqueeze(2), false).squeeze_dim(2);
        let elem = q.huber_loss(&target.to_kind(Kind::Float), Reduction::None, d.huber_delta);
        let batch = elem.size()[1];
        // Each net's loss is its mean: the gradient of every element is 1/B, whatever k is.
        (elem.sum(Kind::Float) * (1.0 / batch as f64)).backward();
        let elem_host = Vec::<f32>::try_from(elem.detach().to_device(Device::Cpu).flatten(0, -1))?;
        let losses: Vec<f64> = elem_host
            .chunks(batch as usize)
            .map(|row| row.iter().map(|&x| x as f64).sum::<f64>() / batch as f64)
            .collect();
        let mut g = Tensor::cat(&leaves.iter().map(|t| t.grad().view([k, -1])).collect::<Vec<_>>(), 1);
        tch::no_grad(|| -> Result<()> {
            let c = self.config.optim;
            if c.grad_clip_norm > 0.0 {
                // Each net's joint L2 norm, summed on the host in f64 in parameter order.
                let host = Vec::<f32>::try_from(g.to_device(Device::Cpu).flatten(0, -1))?;
                let coefs: Vec<f32> = host
                    .chunks(self.n as usize)
                    .map(|row| {
                        let total = row.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
                        let coef = c.grad_clip_norm / (total + 1e-6);
                        if coef < 1.0 {
                            coef as f32
                        } else {
                            1.0
                        }
                    })
                    .collect();
                let _ = g.g_mul_(&Tensor::from_slice(&coefs).to_device(dev).view([k, 1]));
            }
            let mut sq = self.square_avg.index_select(0, &idx);
            let _ = sq.g_mul_scalar_(c.alpha);
            let _ = sq.g_add_(&(g.square() * (1.0 - c.alpha)));
            let var = if c.centered {
                let mut ga = self.grad_avg.index_select(0, &idx);
                let _ = ga.g_mul_scalar_(c.alpha);
                let _ = ga.g_add_(&(&g * (1.0 - c.alpha)));
                let _ = self.grad_avg.index_copy_(0, &idx, &ga);
                &sq - ga.square()
            } else {
                sq.shallow_clone()
            };
            let step = &g / (var.sqrt() + c.eps);
            let mut p = wo;
            if c.momentum > 0.0 {
                let mut buf = self.momentum_buf.index_select(0, &idx);
                let _ = buf.g_mul_scalar_(c.momentum);
                let _ = buf.g_add_(&step);
                let _ = self.momentum_buf.index_copy_(0, &idx, &buf);
                let _ = p.g_sub_(&(&buf * c.lr));
            } else {
                let _ = p.g_sub_(&(step * c.lr));
            }
            let _ = self.square_avg.index_copy_(0, &idx, &sq);
            let _ = self.online.index_copy_(0, &idx, &p);
            Ok(())
        })?;
        for &i in nets {
            self.gradient_steps[i] += 1;
            if self.gradient_steps[i].is_multiple_of(d.target_update) {
                self.sync_target(i);
            }
        }
        Ok(losses)
    }

    /// Hard update of net `i`: target ← online.
    pub fn sync_target(&mut self, i: usize) {
        tch::no_grad(|| self.target.get(i as i64).copy_(&self.online.get(i as i64)));
    }

    /// Net `i`'s parameters by name, as [`crate::net::QNet`] names and shapes them.
    fn named(&self, rows: &Tensor, i: usize) -> Vec<(String, Tensor)> {
        let row = rows.get(i as i64).to_device(Device::Cpu);
        self.params
            .iter()
            .map(|p| (p.name.clone(), row.narrow(0, p.offset, p.numel).view(p.shape.as_slice()).contiguous()))
            .collect()
    }

    /// Writes net `i`'s weights, target and RMSProp state into `dir` in the per-net format.
    pub fn save_net(&self, i: usize, dir: &Path) -> Result<()> {
        for (rows, name) in [(&self.online, ONLINE_FILE), (&self.target, TARGET_FILE)] {
            let tmp = dir.join(format!("{name}.tmp"));
            Tensor::save_multi(&self.named(rows, i), &tmp)
                .with_context(|| format!("saving {}", tmp.display()))?;
            std::fs::rename(&tmp, dir.join(name))?;
        }
        let mut state = Vec::new();
        for (what, rows) in
            [("square_avg", &self.square_avg), ("grad_avg", &self.grad_avg), ("momentum", &self.momentum_buf)]
        {
            for (name, t) in self.named(rows, i) {
                state.push((key(what, &name), t));
            }
        }
        let tmp = dir.join(format!("{OPTIM_FILE}.tmp"));
        Tensor::save_multi(&state, &tmp).with_context(|| format!("saving {}", tmp.display()))?;
        std::fs::rename(&tmp, dir.join(OPTIM_FILE))?;
        Ok(())
    }

    /// Reads net `i`'s rows from a per-net checkpoint in `dir` (written by [`Population::save_net`]
    /// or by a net trained alone); the target is the online net when its file is absent, the
    /// optimiser state zero when its file is absent.
    pub fn load_net(&mut self, i: usize, dir: &Path, gradient_steps: u64) -> Result<()> {
        let read = |file: &str, rename: &dyn Fn(&str) -> String| -> Result<Option<Tensor>> {
            let path = dir.join(file);
            if !path.exists() {
                return Ok(None);
            }
            let saved = Tensor::load_multi(&path).with_context(|| format!("loading {}", path.display()))?;
            let mut parts = Vec::new();
            for p in &self.params {
                let want = rename(&p.name);
                let Some((_, t)) = saved.iter().find(|(n, _)| *n == want) else {
                    bail!("{}: no '{want}'", path.display());
                };
                if t.size() != p.shape {
                    bail!("{}: '{want}' has shape {:?}, the net {:?}", path.display(), t.size(), p.shape);
                }
                parts.push(t.flatten(0, -1));
            }
            Ok(Some(Tensor::cat(&parts, 0).to_device(self.device)))
        };
        let same = |n: &str| n.to_string();
        let Some(online) = read(ONLINE_FILE, &same)? else {
            bail!("{} holds no {ONLINE_FILE}", dir.display())
        };
        let target = read(TARGET_FILE, &same)?.unwrap_or_else(|| online.copy());
        let ii = i as i64;
        tch::no_grad(|| -> Result<()> {
            self.online.get(ii).copy_(&online);
            self.target.get(ii).copy_(&target);
            for (what, rows) in [
                ("square_avg", &self.square_avg),
                ("grad_avg", &self.grad_avg),
                ("momentum", &self.momentum_buf),
            ] {
                match read(OPTIM_FILE, &|n: &str| key(what, n))? {
                    Some(t) => rows.get(ii).copy_(&t),
                    None => {
                        let _ = rows.get(ii).zero_();
                    }
                }
            }
            Ok(())
        })?;
        self.gradient_steps[i] = gradient_steps;
        Ok(())
    }
}
