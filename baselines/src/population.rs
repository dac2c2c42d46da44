//! A population of DQN learners in one batched graph: P nets of one architecture, each net's
//! parameters one row of a [P, N] tensor, so that one forward gives every net's Q values and one
//! Double-DQN gradient step updates every learning net at once.
//!
//! The step is written out by hand in no-grad mode (no autograd graph): the online nets' forward
//! on s and s′ in one pass ([k, 2B, …]), the targets' on s′ reusing its first convolution's
//! patches, then the backward on the s half. Convolutions are channels-last im2col (one strided
//! copy into a preallocated buffer, patches in (kh, kw, channel) order so that each is a few runs
//! of consecutive floats) + `baddbmm` over the population dimension; their backward is `bmm` for
//! the weights, column sums for the biases (on the CPU a loop per net, on a GPU a GEMM with
//! ones) and strided sums per kernel offset (col2im) for the input. Fully connected layers are
//! `baddbmm`. Every buffer is allocated once ([`Workspace`]); gradients are written by `bmm_out`
//! straight into one [k, N] tensor in row order, and RMSProp with the clip runs on whole [k, N]
//! rows (on the CPU one pass, [`rmsprop_cpu`]; on a GPU the same IEEE operations as whole-tensor
//! passes, as [`crate::optim::RmsProp`] does). A row holds a net's parameters in the order the step reads
//! them (a convolution's weight [out, kh, kw, ch], the first fully connected layer's inputs in
//! the convolutions' channels-last order), converted from and to torch's order when a net is
//! made, saved or loaded.
//!
//! Same science: each net's arithmetic is its own slice of a batched GEMM or element-by-element
//! work, and libtorch's CPU `bmm` computes a slice the same whatever the other slices are
//! (measured for every GEMM of the step: `baselines/tests/population.rs` learns 48 nets in rounds
//! of different sets and compares each, bit for bit, with the net learning alone). The one
//! exception found is the clip's norm: a [1, N]·[N, 1] `bmm` rounds a batch of one differently
//! from a batch of 48, so the norm is summed per net on the host in f64 in a fixed order.
//!
//! Each net's rows start as [`crate::agent::Agent::new`]'s weights for its seed, and a net's
//! checkpoint is written in the per-net format (`online.ot`, `target.ot`, `optim.ot`, torch's
//! layout), so `eval` and `train --resume` read it as they read a net trained alone.

use crate::agent::{init_net, td_target, ONLINE_FILE, OPTIM_FILE, TARGET_FILE};
use crate::config::{DqnConfig, NetKind};
use crate::layout::ObsLayout;
use crate::optim::key;
use crate::replay::Batch;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{Device, Kind, Tensor};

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

/// The leaky ReLU's negative slope (tch's default, which [`crate::net::QNet`] uses).
const SLOPE: f64 = 0.01;

/// How a parameter's torch layout (a [`crate::net::QNet`] variable, a checkpoint) is ordered in
/// a population's row.
#[derive(Debug, Clone, Copy)]
enum Order {
    /// The same element order.
    Same,
    /// A convolution's weight: torch's [out, ch, kh, kw] is the row's [out, kh, kw, ch], the
    /// order of the channels-last patches, so that a patch is runs of `kw·ch` consecutive floats.
    Conv { out: i64, ch: i64, kh: i64, kw: i64 },
    /// The first fully connected layer after the convolutions: torch's input columns
    /// (channel, row, column) then the ego's are the row's (row, column, channel) then the ego's,
    /// so the channels-last output of the last convolution is its input as it lies.
    Flat { rows: i64, ch: i64, h: i64, w: i64 },
}

/// One parameter's place in a net's row.
#[derive(Debug, Clone)]
struct Param {
    name: String,
    /// Its shape as torch holds it.
    shape: Vec<i64>,
    /// Its shape in the row (a convolution's weight as [out, kh·kw·ch]).
    row_shape: Vec<i64>,
    order: Order,
    offset: i64,
    numel: i64,
}

impl Param {
    /// A torch-shaped tensor as this parameter's stretch of a row ([numel]).
    fn to_row(&self, t: &Tensor) -> Tensor {
        match self.order {
            Order::Same => t.reshape([-1]),
            Order::Conv { .. } => t.permute([0, 2, 3, 1]).reshape([-1]),
            Order::Flat { rows, ch, h, w } => {
                let feat = ch * h * w;
                let conv = t
                    .narrow(1, 0, feat)
                    .reshape([rows, ch, h, w])
                    .permute([0, 2, 3, 1])
                    .reshape([rows, feat]);
                Tensor::cat(&[conv, t.narrow(1, feat, self.shape[1] - feat)], 1).reshape([-1])
            }
        }
    }

    /// This parameter's stretch of a row ([numel]) as torch shapes it (contiguous).
    fn torch_shaped(&self, flat: &Tensor) -> Tensor {
        match self.order {
            Order::Same => flat.reshape(self.shape.as_slice()).contiguous(),
            Order::Conv { out, ch, kh, kw } => {
                flat.reshape([out, kh, kw, ch]).permute([0, 3, 1, 2]).contiguous()
            }
            Order::Flat { rows, ch, h, w } => {
                let (feat, cols) = (ch * h * w, self.shape[1]);
                let m = flat.reshape([rows, cols]);
                let conv = m
                    .narrow(1, 0, feat)
                    .reshape([rows, h, w, ch])
                    .permute([0, 3, 1, 2])
                    .reshape([rows, feat]);
                Tensor::cat(&[conv, m.narrow(1, feat, cols - feat)], 1)
            }
        }
    }
}

/// One convolution as the batched forward needs it (input and output channels-last).
#[derive(Debug, Clone, Copy)]
struct Conv {
    /// Input rows (lanes), columns (bins) and channels.
    h: i64,
    w: i64,
    ch: i64,
    kh: i64,
    kw: i64,
    stride: i64,
    out: i64,
    /// Output rows and columns.
    h2: i64,
    w2: i64,
}

impl Conv {
    /// Floats in a patch.
    fn patch(&self) -> i64 {
        self.kh * self.kw * self.ch
    }

    /// Output positions per observation.
    fn pos(&self) -> i64 {
        self.h2 * self.w2
    }
}

/// A forward's activations for up to `cap` nets of `m` observations each (post-activation:
/// the leaky ReLU's sign is its input's, so its backward reads them).
struct Acts {
    /// Per convolution: its patches [cap, m·pos, patch] and its output [cap, m·pos, out].
    cols: Vec<Tensor>,
    a: Vec<Tensor>,
    /// The first fully connected layer's input [cap, m, features] (after convolutions).
    x0: Tensor,
    /// Per fully connected layer its output [cap, m, width]; the last is Q.
    h: Vec<Tensor>,
}

impl Acts {
    fn new(convs: &[Conv], fcs: &[(i64, i64)], cap: i64, m: i64, dev: Device) -> Self {
        let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, dev));
        Self {
            cols: convs.iter().map(|c| z(&[cap, m * c.pos(), c.patch()])).collect(),
            a: convs.iter().map(|c| z(&[cap, m * c.pos(), c.out])).collect(),
            x0: if convs.is_empty() { z(&[0]) } else { z(&[cap, m, fcs[0].0]) },
            h: fcs.iter().map(|&(_, out)| z(&[cap, m, out])).collect(),
        }
    }
}

/// Everything a gradient step writes, allocated once for all P nets and a batch size; a step of
/// k nets uses the first k rows of each buffer.
struct Workspace {
    batch: i64,
    /// Online input: each net's batch of s then its batch of s′ [P, 2B, L].
    x: Tensor,
    /// The online nets' forward on [s; s′] and the targets' on s′.
    on: Acts,
    tg: Acts,
    /// Gradients with respect to Q [P, B, A], to each hidden layer's output [P, B, width] and to
    /// each convolution's output [P, B·pos, out]; a convolution's patches' [P, B·pos, patch].
    dq: Tensor,
    dh: Vec<Tensor>,
    da: Vec<Tensor>,
    dcols: Vec<Tensor>,
    /// Ones [P, 1, B·max pos]: off the CPU a bias's gradient is a GEMM with them.
    ones: Tensor,
    /// The gradient [P, N] (each parameter's gradient a view, in row order) and a temporary.
    g: Tensor,
    t: Tensor,
    /// The learning nets' rows when they are not consecutive (gathered, updated, scattered back).
    wo: Tensor,
    wt: Tensor,
    sq: Tensor,
    ga: Tensor,
    mb: Tensor,
}

/// P nets' weights, their targets and RMSProp state, one row per net.
pub struct Population {
    pub config: DqnConfig,
    pub layout: ObsLayout,
    convs: Vec<Conv>,
    /// Fully connected layers (hidden, then the Q head): (inputs, outputs).
    fcs: Vec<(i64, i64)>,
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
    ws: Option<Workspace>,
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

/// The Huber loss of one error (torch's formula).
fn huber(x: f64, delta: f64) -> f64 {
    let z = x.abs();
    if z < delta {
        0.5 * z * z
    } else {
        delta * (z - 0.5 * delta)
    }
}

/// A contiguous f32 CPU tensor's elements.
fn floats(t: &Tensor) -> &[f32] {
    assert!(t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous());
    // SAFETY: the tensor is a contiguous f32 CPU tensor of numel() elements, and the slice
    // borrows the handle for as long as it is read.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, t.numel()) }
}

/// [`floats`], writable: the caller holds the only handle that reads or writes these elements
/// while the slice lives (the population's buffers are not shared with autograd or threads).
fn floats_mut(t: &mut Tensor) -> &mut [f32] {
    assert!(t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous());
    // SAFETY: as in `floats`; the `&mut` handle is held for the slice's life.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, t.numel()) }
}

/// RMSProp with the clip over k rows on the CPU in one pass: per element exactly the IEEE
/// operations of the whole-tensor passes (and of [`crate::optim::RmsProp`]): g ← g·coef,
/// v ← v·α + (g·g)·(1−α) (centered: ḡ ← ḡ·α + g·(1−α), v − ḡ·ḡ under the root),
/// s ← g / (√v + ε), through the momentum buffer when there is one, p ← p − s·lr. Rust does not
/// contract these into fused multiply-adds, so the result is the passes' bit for bit.
fn rmsprop_cpu(
    c: &crate::config::OptimConfig,
    g: &Tensor,
    coefs: &[f32],
    p: &mut Tensor,
    sq: &mut Tensor,
    ga: Option<&mut Tensor>,
    mb: Option<&mut Tensor>,
) {
    let (a, b, eps, lr, m) =
        (c.alpha as f32, (1.0 - c.alpha) as f32, c.eps as f32, c.lr as f32, c.momentum as f32);
    let n = g.numel() / coefs.len();
    let (g, p, sq) = (floats(g), floats_mut(p), floats_mut(sq));
    let mut ga = ga.map(floats_mut);
    let mut mb = mb.map(floats_mut);
    for (r, &coef) in coefs.iter().enumerate() {
        let span = r * n..(r + 1) * n;
        let (g, p, sq) = (&g[span.clone()], &mut p[span.clone()], &mut sq[span.clone()]);
        match (ga.as_deref_mut(), mb.as_deref_mut()) {
            (None, None) => {
                for ((&g, p), v) in g.iter().zip(p.iter_mut()).zip(sq.iter_mut()) {
                    let g = g * coef;
                    *v = *v * a + (g * g) * b;
                    *p -= (g / (v.sqrt() + eps)) * lr;
                }
            }
            (ga, mb) => {
                let mut ga = ga.map(|x| &mut x[span.clone()]);
                let mut mb = mb.map(|x| &mut x[span.clone()]);
                for i in 0..n {
                    let gi = g[i] * coef;
                    sq[i] = sq[i] * a + (gi * gi) * b;
                    let var = match ga.as_deref_mut() {
                        Some(avg) => {
                            avg[i] = avg[i] * a + gi * b;
                            sq[i] - avg[i] * avg[i]
                        }
                        None => sq[i],
                    };
                    let step = gi / (var.sqrt() + eps);
                    match mb.as_deref_mut() {
                        Some(buf) => {
                            buf[i] = buf[i] * m + step;
                            p[i] -= buf[i] * lr;
                        }
                        None => p[i] -= step * lr,
                    }
                }
            }
        }
    }
}

/// [`rmsprop_cpu`] as whole-tensor passes (any device), `t` a scratch of `g`'s shape.
#[allow(clippy::too_many_arguments)]
fn rmsprop_tensors(
    c: &crate::config::OptimConfig,
    g: &mut Tensor,
    coefs: &[f32],
    t: &Tensor,
    wo: &mut Tensor,
    sq: &mut Tensor,
    ga: Option<&mut Tensor>,
    mb: Option<&mut Tensor>,
) {
    let (k, dev) = (coefs.len() as i64, g.device());
    let mut t = t.shallow_clone();
    if coefs.iter().any(|&x| x < 1.0) {
        let _ = g.g_mul_(&Tensor::from_slice(coefs).to_device(dev).view([k, 1]));
    }
    let _ = sq.g_mul_scalar_(c.alpha);
    let _ = g.mul_out(&t, g);
    let _ = t.g_mul_scalar_(1.0 - c.alpha);
    let _ = sq.g_add_(&t);
    if let Some(avg) = ga {
        let _ = avg.g_mul_scalar_(c.alpha);
        let _ = avg.g_add_(&(&*g * (1.0 - c.alpha)));
        let _ = (&*sq - avg.square()).sqrt_out(&t);
    } else {
        let _ = sq.sqrt_out(&t);
    }
    let _ = t.g_add_scalar_(c.eps);
    let _ = g.div_out(&t, &t);
    if let Some(buf) = mb {
        let _ = buf.g_mul_scalar_(c.momentum);
        let _ = buf.g_add_(&t);
        let _ = wo.g_sub_(&(&*buf * c.lr));
    } else {
        let _ = t.g_mul_scalar_(c.lr);
        let _ = wo.g_sub_(&t);
    }
}

impl Population {
    /// One net per seed, each initialised exactly as [`crate::agent::Agent::new`] initialises a
    /// net with that seed; the targets equal the online nets.
    pub fn new(config: DqnConfig, layout: ObsLayout, seeds: &[u64], device: Device) -> Result<Self> {
        if seeds.is_empty() {
            bail!("a population needs at least one net");
        }
        let mut convs = Vec::new();
        let mut features = layout.obs_len as i64;
        if config.net.kind == NetKind::Conv {
            let (mut h, mut w, mut ch) = (layout.lanes as i64, layout.bins as i64, layout.channels as i64);
            for c in &config.net.conv {
                let (h2, w2) = (h - c.height + 1, (w - c.width) / c.stride + 1);
                convs.push(Conv {
                    h,
                    w,
                    ch,
                    kh: c.height,
                    kw: c.width,
                    stride: c.stride,
                    out: c.channels,
                    h2,
                    w2,
                });
                (h, w, ch) = (h2, w2, c.channels);
            }
            features = h * w * ch + layout.ego_len as i64;
        }
        let mut fcs = Vec::new();
        for &width in config.net.hidden.iter().chain(std::iter::once(&(layout.n_actions as i64))) {
            fcs.push((features, width));
            features = width;
        }
        let names = param_names(&config);
        let mut rows = Vec::with_capacity(seeds.len());
        let mut params: Vec<Param> = Vec::new();
        for &seed in seeds {
            let (vs, _) = init_net(&config, layout, seed)?;
            let vars = vs.variables();
            let mut parts = Vec::with_capacity(names.len());
            let mut offset = 0;
            for (j, name) in names.iter().enumerate() {
                let Some(t) = vars.get(name) else { bail!("the net has no variable '{name}'") };
                if params.len() < names.len() {
                    let shape = t.size();
                    let (order, row_shape) = match (j < 2 * convs.len(), j == 2 * convs.len()) {
                        (true, _) if j % 2 == 0 => {
                            let c = convs[j / 2];
                            (Order::Conv { out: c.out, ch: c.ch, kh: c.kh, kw: c.kw }, vec![c.out, c.patch()])
                        }
                        (false, true) if !convs.is_empty() => {
                            let c = convs[convs.len() - 1];
                            (Order::Flat { rows: shape[0], ch: c.out, h: c.h2, w: c.w2 }, shape.clone())
                        }
                        _ => (Order::Same, shape.clone()),
                    };
                    params.push(Param {
                        name: name.clone(),
                        shape,
                        row_shape,
                        order,
                        offset,
                        numel: t.numel() as i64,
                    });
                }
                offset += t.numel() as i64;
                parts.push(params[j].to_row(&t.detach()));
            }
            if vars.len() != names.len() {
                bail!("the net has variables the population does not know: {:?}", vars.keys());
            }
            rows.push(Tensor::cat(&parts, 0));
        }
        let n = params.iter().map(|p| p.numel).sum();
        let online = Tensor::stack(&rows, 0).to_device(device);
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
            ws: None,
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

    /// Views of `rows` ([k, N]) as each parameter's [k, …row shape].
    fn views(&self, rows: &Tensor) -> Vec<Tensor> {
        let k = rows.size()[0];
        self.params
            .iter()
            .map(|p| {
                let mut shape = vec![k];
                shape.extend(&p.row_shape);
                rows.narrow(1, p.offset, p.numel).view(shape.as_slice())
            })
            .collect()
    }

    /// Q values [k, m, A] of k nets (their parameter views `w`) on their observations x
    /// [k, m, L], written into `acts` (its first k rows). With `cols0` the first convolution's
    /// patches are those given (the patches of the same observations, made by another forward).
    fn forward(&self, w: &[Tensor], x: &Tensor, acts: &Acts, cols0: Option<&Tensor>) -> Tensor {
        let (k, m) = (x.size()[0], x.size()[1]);
        let l = &self.layout;
        let mut j = 0;
        let mut h = if self.convs.is_empty() {
            x.shallow_clone()
        } else {
            // The grid channels-last, [k, m, lanes, bins, channels], as the observation stores it.
            let mut input = x.narrow(2, l.grid_offset as i64, l.grid_len() as i64).view([
                k,
                m,
                l.lanes as i64,
                l.bins as i64,
                l.channels as i64,
            ]);
            for (i, c) in self.convs.iter().enumerate() {
                let cols = match cols0 {
                    Some(given) if i == 0 => given.shallow_clone(),
                    _ => {
                        // Patches [k, m, h2, w2, kh, kw, ch]: runs of kw·ch consecutive floats.
                        let cols = acts.cols[i].narrow(0, 0, k);
                        let src =
                            input.unfold(2, c.kh, 1).unfold(3, c.kw, c.stride).permute([0, 1, 2, 3, 5, 6, 4]);
                        cols.view(&[k, m, c.h2, c.w2, c.kh, c.kw, c.ch][..]).copy_(&src);
                        cols
                    }
                };
                let mut a = acts.a[i].narrow(0, 0, k);
                let _ = w[j + 1].unsqueeze(1).baddbmm_out(&a, &cols, &w[j].transpose(1, 2));
                let _ = a.leaky_relu_();
                j += 2;
                input = a.view([k, m, c.h2, c.w2, c.out]);
            }
            // The flattened output (row, column, channel: the first layer's row order), then the ego.
            let feat = self.fcs[0].0 - l.ego_len as i64;
            let x0 = acts.x0.narrow(0, 0, k);
            x0.narrow(2, 0, feat).copy_(&input.view([k, m, feat]));
            x0.narrow(2, feat, l.ego_len as i64).copy_(&x.narrow(2, l.ego_offset as i64, l.ego_len as i64));
            x0
        };
        for i in 0..self.fcs.len() {
            let mut out = acts.h[i].narrow(0, 0, k);
            let _ = w[j + 1].unsqueeze(1).baddbmm_out(&out, &h, &w[j].transpose(1, 2));
            if i + 1 < self.fcs.len() {
                let _ = out.leaky_relu_();
            }
            h = out;
            j += 2;
        }
        h
    }

    /// Every net's Q values [P, n, A] on its own observations [P, n, L] (no gradient).
    pub fn q_values(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let x = obs.to_device(self.device);
            let (p, m) = (x.size()[0], x.size()[1]);
            let acts = Acts::new(&self.convs, &self.fcs, p, m, self.device);
            self.forward(&self.views(&self.online), &x, &acts, None)
        })
    }

    fn workspace(&self, batch: i64) -> Workspace {
        let (p, n, dev) = (self.len() as i64, self.n, self.device);
        let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, dev));
        let hidden = &self.fcs[..self.fcs.len() - 1];
        let max_pos = self.convs.iter().map(|c| c.pos()).max().unwrap_or(1);
        Workspace {
            batch,
            x: z(&[p, 2 * batch, self.layout.obs_len as i64]),
            on: Acts::new(&self.convs, &self.fcs, p, 2 * batch, dev),
            tg: Acts::new(&self.convs, &self.fcs, p, batch, dev),
            dq: z(&[p, batch, self.layout.n_actions as i64]),
            dh: hidden.iter().map(|&(_, out)| z(&[p, batch, out])).collect(),
            da: self.convs.iter().map(|c| z(&[p, batch * c.pos(), c.out])).collect(),
            dcols: self.convs.iter().map(|c| z(&[p, batch * c.pos(), c.patch()])).collect(),
            ones: Tensor::ones([p, 1, batch * max_pos], (Kind::Float, dev)),
            g: z(&[p, n]),
            t: z(&[p, n]),
            wo: z(&[p, n]),
            wt: z(&[p, n]),
            sq: z(&[p, n]),
            ga: z(&[p, n]),
            mb: z(&[p, n]),
        }
    }

    /// One Double-DQN gradient step for each net in `nets` (distinct indices) on its batch of
    /// `b` ([k, B, …], net `nets[i]`'s batch at index i); returns each net's mean Huber loss.
    /// A net's step is the same arithmetic whichever other nets learn with it: every operation
    /// is either one batched GEMM slice per net or element by element.
    pub fn learn(&mut self, nets: &[usize], b: &Batch) -> Result<Vec<f64>> {
        let k = nets.len();
        if k == 0 {
            return Ok(Vec::new());
        }
        let p = self.len();
        let mut seen = vec![false; p];
        for &i in nets {
            if i >= p || std::mem::replace(&mut seen[i], true) {
                bail!("learn: net {i} is not a distinct net of this population of {p}");
            }
        }
        let batch = b.obs.size().get(1).copied().unwrap_or(0);
        let want = [k as i64, batch, self.layout.obs_len as i64];
        if b.obs.size() != want || b.next_obs.size() != want || batch == 0 {
            bail!(
                "learn: a batch of {k} nets' observations is [{k}, B, {}], not {:?}",
                want[2],
                b.obs.size()
            );
        }
        if self.ws.as_ref().is_none_or(|w| w.batch != batch) {
            self.ws = Some(self.workspace(batch));
        }
        let ws = self.ws.take().expect("the workspace was just made");
        let losses = tch::no_grad(|| self.step(nets, b, &ws));
        self.ws = Some(ws);
        let losses = losses?;
        let d = self.config.dqn;
        for &i in nets {
            self.gradient_steps[i] += 1;
            if self.gradient_steps[i].is_multiple_of(d.target_update) {
                self.sync_target(i);
            }
        }
        Ok(losses)
    }

    /// A bias's gradient: the column sums of `dz` ([k, n, out], contiguous) into parameter
    /// `pi`'s stretch of each of `g`'s k rows (`view`, [k, out]). On the CPU a loop that adds the
    /// n rows in order, the same for a net whatever k is; elsewhere one GEMM with `ones`.
    fn bias_grad(&self, g: &Tensor, pi: usize, dz: &Tensor, view: &Tensor, ones: &Tensor) {
        if self.device != Device::Cpu {
            let _ = ones.bmm_out(&view.unsqueeze(1), dz);
            return;
        }
        let (k, n, out) = (dz.size()[0] as usize, dz.size()[1] as usize, dz.size()[2] as usize);
        let (offset, width) = (self.params[pi].offset as usize, self.n as usize);
        let mut g = g.shallow_clone();
        let (dst, src) = (floats_mut(&mut g), floats(dz));
        for r in 0..k {
            let sum = &mut dst[r * width + offset..][..out];
            sum.fill(0.0);
            for row in src[r * n * out..(r + 1) * n * out].chunks_exact(out) {
                for (s, &x) in sum.iter_mut().zip(row) {
                    *s += x;
                }
            }
        }
    }

    /// Each row's sum of squares of `g` ([k, N], contiguous). On the CPU a loop over the row in
    /// f64 in one fixed order, so a net's norm is the same whatever k is (a batched GEMM or a
    /// reduction is not: libtorch's `bmm` of [1, N]·[N, 1] slices gives a one-slice batch another
    /// rounding than a batch of 48, measured by tests/population.rs); on a GPU one reduction,
    /// and there bit-identity across k is not claimed.
    fn squared_norms(&self, g: &Tensor) -> Result<Vec<f64>> {
        let (k, n) = (g.size()[0] as usize, self.n as usize);
        if self.device != Device::Cpu {
            let sums = g.square().sum_dim_intlist(1, false, Kind::Float).to_device(Device::Cpu);
            return Ok(Vec::<f32>::try_from(sums)?.into_iter().map(f64::from).collect());
        }
        assert!(g.is_contiguous() && g.kind() == Kind::Float && g.numel() == k * n);
        // SAFETY: `g` is a contiguous f32 CPU tensor of k·n elements that lives, unaliased by
        // any writer, for the whole of this call.
        let data = unsafe { std::slice::from_raw_parts(g.data_ptr() as *const f32, k * n) };
        Ok(data
            .chunks_exact(n)
            .map(|row| {
                let mut acc = [0f64; 8];
                let chunks = row.chunks_exact(8);
                let tail = chunks.remainder();
                for c in chunks {
                    for (a, &x) in acc.iter_mut().zip(c) {
                        *a += f64::from(x) * f64::from(x);
                    }
                }
                for (a, &x) in acc.iter_mut().zip(tail) {
                    *a += f64::from(x) * f64::from(x);
                }
                ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
            })
            .collect())
    }

    /// [`Population::learn`]'s arithmetic: forwards, the hand-written backward, the clip and
    /// RMSProp, all into `ws` and the nets' rows.
    fn step(&mut self, nets: &[usize], b: &Batch, ws: &Workspace) -> Result<Vec<f64>> {
        let (d, c, dev) = (self.config.dqn, self.config.optim, self.device);
        let (k, bs) = (nets.len() as i64, ws.batch);
        // The learning nets' rows: views when they are consecutive, gathered copies otherwise.
        let first = nets[0];
        let consecutive = nets.iter().enumerate().all(|(i, &n)| n == first + i);
        let idx = (!consecutive)
            .then(|| Tensor::from_slice(&nets.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(dev));
        let rows = |all: &Tensor, buf: &Tensor| match &idx {
            None => all.narrow(0, first as i64, k),
            Some(ix) => all.index_select_out(&buf.narrow(0, 0, k), 0, ix),
        };
        let (mut wo, wt) = (rows(&self.online, &ws.wo), rows(&self.target, &ws.wt));
        let (vo, vt) = (self.views(&wo), self.views(&wt));

        // Forwards: the online nets on [s; s′] in one pass, the targets on s′ (its first
        // convolution's patches are the online pass's).
        let x = ws.x.narrow(0, 0, k);
        x.narrow(1, 0, bs).copy_(&b.obs);
        x.narrow(1, bs, bs).copy_(&b.next_obs);
        let q_on = self.forward(&vo, &x, &ws.on, None);
        let cols0 =
            self.convs.first().map(|c| ws.on.cols[0].narrow(0, 0, k).narrow(1, bs * c.pos(), bs * c.pos()));
        let q_t = self.forward(&vt, &x.narrow(1, bs, bs), &ws.tg, cols0.as_ref());
        let (mask, reward, term) =
            (b.next_mask.to_device(dev), b.reward.to_device(dev), b.terminal.to_device(dev));
        let next_online = q_on.narrow(1, bs, bs);
        let y = td_target(&q_t, d.double.then_some(&next_online), &mask, &reward, &term, d.gamma);
        let act = b.action.to_device(dev).unsqueeze(2);
        let diff = q_on.narrow(1, 0, bs).gather(2, &act, false).squeeze_dim(2) - y.to_kind(Kind::Float);
        let host = Vec::<f32>::try_from(diff.to_device(Device::Cpu).reshape([-1]))?;
        let losses = host
            .chunks(bs as usize)
            .map(|row| row.iter().map(|&x| huber(x as f64, d.huber_delta)).sum::<f64>() / bs as f64)
            .collect();

        // Backward by hand, on the s half of the online pass. dL/dq of each net's mean loss.
        let gq = diff.clamp(-d.huber_delta, d.huber_delta) * (1.0 / bs as f64);
        let mut dq = ws.dq.narrow(0, 0, k);
        let _ = dq.zero_();
        let _ = dq.scatter_(2, &act, &gq.unsqueeze(2));
        let g = ws.g.narrow(0, 0, k);
        let gv = self.views(&g);
        let ones = |n: i64| ws.ones.narrow(0, 0, k).narrow(2, 0, n);
        let mut j = 2 * (self.convs.len() + self.fcs.len());
        let mut dout = dq;
        for i in (0..self.fcs.len()).rev() {
            j -= 2;
            let input = if i > 0 {
                ws.on.h[i - 1].narrow(0, 0, k).narrow(1, 0, bs)
            } else if self.convs.is_empty() {
                x.narrow(1, 0, bs)
            } else {
                ws.on.x0.narrow(0, 0, k).narrow(1, 0, bs)
            };
            let _ = dout.transpose(1, 2).bmm_out(&gv[j], &input);
            self.bias_grad(&g, j + 1, &dout, &gv[j + 1], &ones(bs));
            if i > 0 {
                let dh = ws.dh[i - 1].narrow(0, 0, k);
                let _ = dout.bmm_out(&dh, &vo[j]);
                let _ = input.leaky_relu_backward_grad_input(&dh, &dh, SLOPE, true);
                dout = dh;
            } else if let Some(last) = self.convs.last() {
                let da = ws.da[self.convs.len() - 1].narrow(0, 0, k);
                let feat = last.pos() * last.out;
                let _ = dout.bmm_out(&da.view([k, bs, feat]), &vo[j].narrow(2, 0, feat));
                dout = da;
            }
        }
        for (i, cv) in self.convs.iter().enumerate().rev() {
            j -= 2;
            let n = bs * cv.pos();
            let dz = dout;
            let _ = ws.on.a[i]
                .narrow(0, 0, k)
                .narrow(1, 0, n)
                .leaky_relu_backward_grad_input(&dz, &dz, SLOPE, true);
            let _ = dz.transpose(1, 2).bmm_out(&gv[j], &ws.on.cols[i].narrow(0, 0, k).narrow(1, 0, n));
            self.bias_grad(&g, j + 1, &dz, &gv[j + 1], &ones(n));
            if i == 0 {
                break;
            }
            // Into the previous output: each patch element back where it was read from (col2im),
            // one strided sum per kernel offset.
            let dcols = ws.dcols[i].narrow(0, 0, k);
            let _ = dz.bmm_out(&dcols, &vo[j]);
            let mut da = ws.da[i - 1].narrow(0, 0, k);
            let _ = da.zero_();
            let da4 = da.view([k * bs, cv.h, cv.w, cv.ch]);
            let dc = dcols.view([k * bs, cv.h2, cv.w2, cv.kh, cv.kw, cv.ch]);
            for u in 0..cv.kh {
                for v in 0..cv.kw {
                    let mut dst =
                        da4.narrow(1, u, cv.h2).slice(2, v, v + cv.stride * (cv.w2 - 1) + 1, cv.stride);
                    let _ = dst.g_add_(&dc.select(3, u).select(3, v));
                }
            }
            dout = da;
        }

        // The clip: each net's joint L2 norm and its factor.
        let mut g = g;
        let coefs: Vec<f32> = if c.grad_clip_norm > 0.0 {
            self.squared_norms(&g)?
                .iter()
                .map(|&s| {
                    let coef = c.grad_clip_norm / (s.sqrt() + 1e-6);
                    if coef < 1.0 {
                        coef as f32
                    } else {
                        1.0
                    }
                })
                .collect()
        } else {
            vec![1.0; k as usize]
        };

        let mut sq = rows(&self.square_avg, &ws.sq);
        let mut ga = c.centered.then(|| rows(&self.grad_avg, &ws.ga));
        let mut mb = (c.momentum > 0.0).then(|| rows(&self.momentum_buf, &ws.mb));
        if dev == Device::Cpu {
            rmsprop_cpu(&c, &g, &coefs, &mut wo, &mut sq, ga.as_mut(), mb.as_mut());
        } else {
            rmsprop_tensors(
                &c,
                &mut g,
                &coefs,
                &ws.t.narrow(0, 0, k),
                &mut wo,
                &mut sq,
                ga.as_mut(),
                mb.as_mut(),
            );
        }
        if let Some(ix) = &idx {
            let _ = self.online.index_copy_(0, ix, &wo);
            let _ = self.square_avg.index_copy_(0, ix, &sq);
            if let Some(avg) = &ga {
                let _ = self.grad_avg.index_copy_(0, ix, avg);
            }
            if let Some(buf) = &mb {
                let _ = self.momentum_buf.index_copy_(0, ix, buf);
            }
        }
        Ok(losses)
    }

    /// Hard update of net `i`: target ← online.
    pub fn sync_target(&mut self, i: usize) {
        tch::no_grad(|| self.target.get(i as i64).copy_(&self.online.get(i as i64)));
    }

    /// Net `i`'s parameters by name, as [`crate::net::QNet`] names and shapes them, each in a
    /// storage of its own (a view would save the whole population's storage into every file).
    fn named(&self, rows: &Tensor, i: usize) -> Vec<(String, Tensor)> {
        let row = rows.get(i as i64).to_device(Device::Cpu);
        self.params
            .iter()
            .map(|p| (p.name.clone(), p.torch_shaped(&row.narrow(0, p.offset, p.numel)).copy()))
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
                parts.push(p.to_row(t));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::OptimConfig;

    /// The CPU's one-pass RMSProp is the whole-tensor passes, for every variant (plain,
    /// centered, momentum) and with the clip's factors: the running averages bit for bit, the
    /// weights and the momentum buffer to an ulp of the step's size. Only the square root differs: libtorch's CPU
    /// `sqrt` is MKL VML's, which is not correctly rounded (measured: 1 ulp off IEEE √ for ~20 %
    /// of uniform random floats), Rust's `f32::sqrt` is IEEE's.
    #[test]
    fn one_pass_rmsprop_is_the_tensor_passes() {
        tch::manual_seed(3);
        let base = DqnConfig::reference().optim;
        for (centered, momentum) in [(false, 0.0), (true, 0.0), (false, 0.9), (true, 0.5)] {
            let c = OptimConfig { centered, momentum, ..base };
            let (k, n) = (3, 1001);
            let g = Tensor::randn([k, n], (Kind::Float, Device::Cpu));
            let p = Tensor::randn([k, n], (Kind::Float, Device::Cpu));
            let sq = Tensor::rand([k, n], (Kind::Float, Device::Cpu)) + 1.0; // above ḡ², no NaN
            let ga = Tensor::randn([k, n], (Kind::Float, Device::Cpu)) * 0.1;
            let mb = Tensor::randn([k, n], (Kind::Float, Device::Cpu));
            let coefs = [1.0f32, 0.37, 1.0];
            let run = |one_pass: bool| {
                let (mut g, mut p, mut sq, mut ga, mut mb) =
                    (g.copy(), p.copy(), sq.copy(), ga.copy(), mb.copy());
                let (ga_o, mb_o) = (centered.then_some(&mut ga), (momentum > 0.0).then_some(&mut mb));
                if one_pass {
                    rmsprop_cpu(&c, &g, &coefs, &mut p, &mut sq, ga_o, mb_o);
                } else {
                    let t = g.zeros_like();
                    rmsprop_tensors(&c, &mut g, &coefs, &t, &mut p, &mut sq, ga_o, mb_o);
                }
                [p, sq, ga, mb].map(|t| {
                    Vec::<f32>::try_from(t.reshape([-1]))
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect::<Vec<_>>()
                })
            };
            let (a, b) = (run(true), run(false));
            // Exact where no square root enters; else within an ulp of the step's size (the
            // roots differ by an ulp, see above).
            let exact = [false, true, true, false];
            for ((what, (x, y)), exact) in
                ["weights", "square_avg", "grad_avg", "momentum"].iter().zip(a.iter().zip(&b)).zip(exact)
            {
                let off = |u: u32, v: u32| {
                    let (u, v) = (f32::from_bits(u), f32::from_bits(v));
                    if exact {
                        u.to_bits() != v.to_bits()
                    } else {
                        (u - v).abs() > 1e-6 * v.abs().max(1.0)
                    }
                };
                let wrong = x.iter().zip(y).filter(|(u, v)| off(**u, **v)).count();
                let first = x
                    .iter()
                    .zip(y)
                    .position(|(u, v)| off(*u, *v))
                    .map(|i| (i, f32::from_bits(x[i]), f32::from_bits(y[i])));
                assert_eq!(wrong, 0, "{what} (centered {centered}, momentum {momentum}): first {first:?}");
            }
            assert_ne!(
                a[0],
                Vec::<f32>::try_from(p.reshape([-1]))
                    .unwrap()
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            );
        }
    }
}
