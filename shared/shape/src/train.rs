//! Training: stage 1 auto-decoder (decoder weights and per-shape codes), stage 2 the flow by
//! maximum likelihood on the learned codes.
//!
//! Stage 1 loss per step over a batch of shapes b with samples (x, s):
//! `1/(B S) sum |clamp(F(x, z_b)) - clamp(s)| + lambda_code / B * sum_b ||z_b||^2`
//! (DeepSDF: clamp at +-0.1 on both prediction and target), Adam on the decoder and, lazily,
//! on the codes of the batch; learning rates halved at 50 %, 75 % and 90 % of the steps.
//! Every step's batch comes from an RNG seeded by `(seed, step)`, so a run resumed from a
//! checkpoint is bit-identical to an uninterrupted one.

use crate::decoder::{CODE_DIM, Decoder, DecoderGrads};
use crate::flow::{Flow, FlowGrads};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Training samples of one shape in its normalized frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeSamples {
    /// Points q.
    pub points: Vec<[f64; 3]>,
    /// SDF values at the points.
    pub sdf: Vec<f64>,
}

/// Stage-1 hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderTrainConfig {
    /// Hidden width.
    pub width: usize,
    /// Code dimension (16 for NF models; the DSP-SLAM baseline uses 64).
    #[serde(default = "default_code_dim")]
    pub code_dim: usize,
    /// Optimisation steps.
    pub steps: usize,
    /// Shapes per step.
    pub shapes_per_batch: usize,
    /// Samples per shape per step.
    pub samples_per_shape: usize,
    /// SDF clamp.
    pub clamp: f64,
    /// Code regularisation lambda.
    pub code_reg: f64,
    /// Decoder learning rate.
    pub lr_decoder: f64,
    /// Code learning rate.
    pub lr_codes: f64,
    /// Initial code std.
    pub code_init_std: f64,
    /// Seed of initialisation and batches.
    pub seed: u64,
}

fn default_code_dim() -> usize {
    CODE_DIM
}

impl Default for DecoderTrainConfig {
    fn default() -> Self {
        DecoderTrainConfig {
            width: 32,
            code_dim: CODE_DIM,
            steps: 4000,
            shapes_per_batch: 8,
            samples_per_shape: 1024,
            clamp: 0.1,
            code_reg: 1e-4,
            lr_decoder: 1e-3,
            lr_codes: 2e-3,
            code_init_std: 0.01,
            seed: 1,
        }
    }
}

fn lr_factor(step: usize, steps: usize) -> f64 {
    let f = step as f64 / steps.max(1) as f64;
    if f < 0.5 {
        1.0
    } else if f < 0.75 {
        0.5
    } else if f < 0.9 {
        0.25
    } else {
        0.125
    }
}

/// Flattened decoder parameters (layer by layer: weights then biases).
pub fn decoder_params(d: &Decoder) -> Vec<f64> {
    let mut p = Vec::with_capacity(d.n_params());
    for l in &d.layers {
        p.extend_from_slice(&l.w);
        p.extend_from_slice(&l.b);
    }
    p
}

/// Sets decoder parameters from [`decoder_params`] order.
pub fn set_decoder_params(d: &mut Decoder, p: &[f64]) {
    let mut i = 0;
    for l in &mut d.layers {
        let nw = l.w.len();
        l.w.copy_from_slice(&p[i..i + nw]);
        i += nw;
        let nb = l.b.len();
        l.b.copy_from_slice(&p[i..i + nb]);
        i += nb;
    }
    d.refresh();
}

fn flat_grads(g: &DecoderGrads) -> impl Iterator<Item = &f64> {
    g.layers.iter().flat_map(|(w, b)| w.iter().chain(b.iter()))
}

/// Stage-1 state: everything a checkpoint holds.
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderTrainer {
    /// Hyper-parameters.
    pub config: DecoderTrainConfig,
    /// F_theta being trained.
    pub decoder: Decoder,
    /// Per-shape codes (`code_dim` values each).
    pub codes: Vec<Vec<f64>>,
    /// Completed steps.
    pub step: usize,
    /// Adam first/second moments of the decoder parameters.
    pub m_dec: Vec<f64>,
    /// Adam second moments of the decoder parameters.
    pub v_dec: Vec<f64>,
    /// Adam moments of the codes (first, second) and per-code step counts.
    pub m_codes: Vec<Vec<f64>>,
    /// Second moments of the codes.
    pub v_codes: Vec<Vec<f64>>,
    /// Adam step count per code.
    pub code_steps: Vec<u64>,
}

/// One batch: for each shape index, the sample indices.
pub type Batch = Vec<(usize, Vec<usize>)>;

/// Stage-1 loss and gradients for a batch (the function the trainer differentiates; exposed
/// for the finite-difference test). Returns (loss, decoder grads, code grads per batch entry).
pub fn batch_loss_and_grad(
    decoder: &Decoder,
    codes: &[Vec<f64>],
    data: &[ShapeSamples],
    batch: &Batch,
    clamp: f64,
    code_reg: f64,
) -> (f64, DecoderGrads, Vec<Vec<f64>>) {
    let cd = decoder.code_dim;
    let cap = batch.iter().map(|(_, s)| s.len()).max().unwrap_or(1).max(1);
    let mut ws = decoder.workspace(cap);
    let mut grads = DecoderGrads::zeros(decoder.width, cd);
    let mut jz = vec![0.0; cap * cd];
    let mut pts = Vec::with_capacity(cap);
    let mut seed = vec![0.0; cap];
    let total: usize = batch.iter().map(|(_, s)| s.len()).sum();
    let inv = 1.0 / total.max(1) as f64;
    let nb = batch.len().max(1) as f64;
    let mut loss = 0.0;
    let mut code_grads = Vec::with_capacity(batch.len());
    for (shape, idx) in batch {
        let z = &codes[*shape];
        pts.clear();
        pts.extend(idx.iter().map(|&i| data[*shape].points[i]));
        decoder.forward(&pts, z, &mut ws);
        for (k, &i) in idx.iter().enumerate() {
            let f = ws.sdf()[k];
            let t = data[*shape].sdf[i].clamp(-clamp, clamp);
            let fc = f.clamp(-clamp, clamp);
            loss += (fc - t).abs() * inv;
            let inside = f > -clamp && f < clamp;
            seed[k] = if inside && fc != t {
                (fc - t).signum() * inv
            } else {
                0.0
            };
        }
        decoder.backward(
            &mut ws,
            &seed[..idx.len()],
            None,
            Some(&mut jz[..idx.len() * cd]),
            Some(&mut grads),
        );
        let mut gz = vec![0.0; cd];
        for row in jz[..idx.len() * cd].chunks_exact(cd) {
            for k in 0..cd {
                gz[k] += row[k];
            }
        }
        for k in 0..cd {
            loss += code_reg / nb * z[k] * z[k];
            gz[k] += 2.0 * code_reg / nb * z[k];
        }
        code_grads.push(gz);
    }
    (loss, grads, code_grads)
}

impl DecoderTrainer {
    /// Fresh state for `n_shapes` shapes.
    pub fn new(config: DecoderTrainConfig, n_shapes: usize) -> DecoderTrainer {
        let cd = config.code_dim;
        let decoder = Decoder::new(config.width, cd, config.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0xc0de);
        let codes = (0..n_shapes)
            .map(|_| {
                let mut c = vec![0.0; cd];
                for v in c.iter_mut() {
                    let (u1, u2): (f64, f64) = (rng.random(), rng.random());
                    *v = config.code_init_std
                        * (-2.0 * (1.0 - u1).ln()).sqrt()
                        * (2.0 * std::f64::consts::PI * u2).cos();
                }
                c
            })
            .collect();
        let np = decoder.n_params();
        DecoderTrainer {
            config,
            decoder,
            codes,
            step: 0,
            m_dec: vec![0.0; np],
            v_dec: vec![0.0; np],
            m_codes: vec![vec![0.0; cd]; n_shapes],
            v_codes: vec![vec![0.0; cd]; n_shapes],
            code_steps: vec![0; n_shapes],
        }
    }

    /// The batch of step `step` (deterministic in seed and step).
    pub fn batch(&self, data: &[ShapeSamples], step: usize) -> Batch {
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.config.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (step as u64).wrapping_add(1),
        );
        let n = data.len();
        let b = self.config.shapes_per_batch.min(n);
        // Shapes: a seeded partial Fisher-Yates.
        let mut order: Vec<usize> = (0..n).collect();
        for i in 0..b {
            let j = rng.random_range(i..n);
            order.swap(i, j);
        }
        order[..b]
            .iter()
            .map(|&s| {
                let m = data[s].points.len();
                let idx = (0..self.config.samples_per_shape.min(m))
                    .map(|_| rng.random_range(0..m))
                    .collect();
                (s, idx)
            })
            .collect()
    }

    /// One Adam step; returns the batch loss.
    pub fn train_step(&mut self, data: &[ShapeSamples]) -> f64 {
        let batch = self.batch(data, self.step);
        let (loss, grads, code_grads) = batch_loss_and_grad(
            &self.decoder,
            &self.codes,
            data,
            &batch,
            self.config.clamp,
            self.config.code_reg,
        );
        let f = lr_factor(self.step, self.config.steps);
        let (b1, b2, eps) = (0.9, 0.999, 1e-8);
        let t = (self.step + 1) as i32;
        let lr = self.config.lr_decoder * f;
        let mut p = decoder_params(&self.decoder);
        for (i, g) in flat_grads(&grads).enumerate() {
            self.m_dec[i] = b1 * self.m_dec[i] + (1.0 - b1) * g;
            self.v_dec[i] = b2 * self.v_dec[i] + (1.0 - b2) * g * g;
            let mh = self.m_dec[i] / (1.0 - b1.powi(t));
            let vh = self.v_dec[i] / (1.0 - b2.powi(t));
            p[i] -= lr * mh / (vh.sqrt() + eps);
        }
        set_decoder_params(&mut self.decoder, &p);
        let lrc = self.config.lr_codes * f;
        for ((s, _), g) in batch.iter().zip(&code_grads) {
            self.code_steps[*s] += 1;
            let tc = self.code_steps[*s] as i32;
            for k in 0..self.config.code_dim {
                self.m_codes[*s][k] = b1 * self.m_codes[*s][k] + (1.0 - b1) * g[k];
                self.v_codes[*s][k] = b2 * self.v_codes[*s][k] + (1.0 - b2) * g[k] * g[k];
                let mh = self.m_codes[*s][k] / (1.0 - b1.powi(tc));
                let vh = self.v_codes[*s][k] / (1.0 - b2.powi(tc));
                self.codes[*s][k] -= lrc * mh / (vh.sqrt() + eps);
            }
        }
        self.step += 1;
        loss
    }

    /// Mean clamped L1 error of the current model over all samples of all shapes (full pass).
    pub fn mean_l1(&self, data: &[ShapeSamples]) -> f64 {
        let mut sum = 0.0;
        let mut n = 0usize;
        let c = self.config.clamp;
        for (s, d) in data.iter().enumerate() {
            let pred = self.decoder.sdf(&d.points, &self.codes[s]);
            for (p, t) in pred.iter().zip(&d.sdf) {
                sum += (p.clamp(-c, c) - t.clamp(-c, c)).abs();
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }
}

/// Stage-2 hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlowTrainConfig {
    /// Kernel/orthogonal layer pairs.
    pub layers: usize,
    /// Householder reflections per orthogonal layer.
    pub reflections: usize,
    /// Logistic kernels per dimension.
    pub kernels: usize,
    /// Adam steps (full batch).
    pub steps: usize,
    /// Learning rate.
    pub lr: f64,
    /// Seed (rotation init).
    pub seed: u64,
}

impl Default for FlowTrainConfig {
    fn default() -> Self {
        FlowTrainConfig {
            layers: 3,
            reflections: 16,
            kernels: 8,
            steps: 500,
            lr: 2e-3,
            seed: 2,
        }
    }
}

/// Mean negative log-likelihood of codes and its gradient (flattened, [`Flow::params`] order).
pub fn flow_nll_and_grad(flow: &Flow, codes: &[[f64; CODE_DIM]]) -> (f64, Vec<f64>) {
    let mut g = FlowGrads::zeros(flow);
    let mut nll = 0.0;
    for z in codes {
        nll += flow.nll_and_grad(z, &mut g);
    }
    let inv = 1.0 / codes.len().max(1) as f64;
    (nll * inv, g.flat().into_iter().map(|v| v * inv).collect())
}

/// Stage 2: data-dependent initialisation, then full-batch Adam on the mean NLL. `progress` is
/// called after every step with (step, nll).
pub fn train_flow(
    codes: &[[f64; CODE_DIM]],
    config: &FlowTrainConfig,
    mut progress: impl FnMut(usize, f64),
) -> Flow {
    let mut flow = Flow::init(
        codes,
        config.layers,
        config.reflections,
        config.kernels,
        config.seed,
    );
    let mut p = flow.params();
    let mut m = vec![0.0; p.len()];
    let mut v = vec![0.0; p.len()];
    let (b1, b2, eps) = (0.9, 0.999, 1e-8);
    let mut best = (f64::INFINITY, p.clone());
    for step in 0..config.steps {
        let (nll, g) = flow_nll_and_grad(&flow, codes);
        if nll < best.0 {
            best = (nll, p.clone());
        }
        let lr = config.lr * lr_factor(step, config.steps);
        let t = (step + 1) as i32;
        for i in 0..p.len() {
            m[i] = b1 * m[i] + (1.0 - b1) * g[i];
            v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
            p[i] -= lr * (m[i] / (1.0 - b1.powi(t))) / ((v[i] / (1.0 - b2.powi(t))).sqrt() + eps);
        }
        flow.set_params(&p);
        progress(step, nll);
    }
    let (nll, _) = flow_nll_and_grad(&flow, codes);
    if best.0 < nll {
        flow.set_params(&best.1);
    }
    flow
}

/// Errors of checkpoint I/O.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File access failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Content is wrong.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        what: String,
    },
}

#[derive(Serialize, Deserialize)]
struct CheckpointMeta {
    step: usize,
    n_shapes: usize,
    config: DecoderTrainConfig,
}

impl DecoderTrainer {
    /// Writes `base.safetensors` + `base.json` with everything needed to resume bit-exactly.
    pub fn save_checkpoint(&self, base: &std::path::Path) -> Result<(), CheckpointError> {
        let st = base.with_extension("safetensors");
        let js = base.with_extension("json");
        let flat = |v: &[Vec<f64>]| -> Vec<f64> { v.iter().flatten().cloned().collect() };
        let steps: Vec<f64> = self.code_steps.iter().map(|&s| s as f64).collect();
        let tensors: Vec<(&str, Vec<f64>)> = vec![
            ("code_steps", steps),
            ("codes", flat(&self.codes)),
            ("decoder", decoder_params(&self.decoder)),
            ("m_codes", flat(&self.m_codes)),
            ("m_dec", self.m_dec.clone()),
            ("v_codes", flat(&self.v_codes)),
            ("v_dec", self.v_dec.clone()),
        ];
        let bytes: Vec<(String, Vec<u8>, usize)> = tensors
            .iter()
            .map(|(n, v)| {
                (
                    n.to_string(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    v.len(),
                )
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
            .iter()
            .map(|(n, b, len)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![*len], b)
                        .expect("tensor"),
                )
            })
            .collect();
        let data = safetensors::serialize(views, None).map_err(|e| CheckpointError::Format {
            path: st.clone(),
            what: e.to_string(),
        })?;
        // Write to temporary names then rename, so an interrupted save never leaves a torn file.
        let tmp = st.with_extension("safetensors.tmp");
        std::fs::write(&tmp, data).map_err(|e| CheckpointError::Io {
            path: tmp.clone(),
            source: e,
        })?;
        std::fs::rename(&tmp, &st).map_err(|e| CheckpointError::Io {
            path: st.clone(),
            source: e,
        })?;
        let meta = CheckpointMeta {
            step: self.step,
            n_shapes: self.codes.len(),
            config: self.config.clone(),
        };
        std::fs::write(&js, serde_json::to_string_pretty(&meta).expect("meta")).map_err(|e| {
            CheckpointError::Io {
                path: js.clone(),
                source: e,
            }
        })
    }

    /// Loads a checkpoint written by [`DecoderTrainer::save_checkpoint`].
    pub fn load_checkpoint(base: &std::path::Path) -> Result<DecoderTrainer, CheckpointError> {
        let st = base.with_extension("safetensors");
        let js = base.with_extension("json");
        let text = std::fs::read_to_string(&js).map_err(|e| CheckpointError::Io {
            path: js.clone(),
            source: e,
        })?;
        let meta: CheckpointMeta =
            serde_json::from_str(&text).map_err(|e| CheckpointError::Format {
                path: js.clone(),
                what: e.to_string(),
            })?;
        let bytes = std::fs::read(&st).map_err(|e| CheckpointError::Io {
            path: st.clone(),
            source: e,
        })?;
        let ferr = |what: String| CheckpointError::Format {
            path: st.clone(),
            what,
        };
        let t = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| ferr(e.to_string()))?;
        let mut tr = DecoderTrainer::new(meta.config.clone(), meta.n_shapes);
        let get = |name: &str, len: usize| -> Result<Vec<f64>, CheckpointError> {
            let v = t
                .tensor(name)
                .map_err(|_| ferr(format!("missing tensor {name}")))?;
            if v.shape() != [len] || v.dtype() != safetensors::Dtype::F64 {
                return Err(ferr(format!(
                    "tensor {name}: shape {:?}, expected [{len}] f64",
                    v.shape()
                )));
            }
            let out: Vec<f64> = v
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8")))
                .collect();
            if out.iter().any(|x| !x.is_finite()) {
                return Err(ferr(format!("tensor {name}: non-finite value")));
            }
            Ok(out)
        };
        let np = tr.decoder.n_params();
        let cd = meta.config.code_dim;
        let nc = meta.n_shapes * cd;
        let unflat =
            |v: Vec<f64>| -> Vec<Vec<f64>> { v.chunks_exact(cd).map(|c| c.to_vec()).collect() };
        set_decoder_params(&mut tr.decoder, &get("decoder", np)?);
        tr.codes = unflat(get("codes", nc)?);
        tr.m_codes = unflat(get("m_codes", nc)?);
        tr.v_codes = unflat(get("v_codes", nc)?);
        tr.m_dec = get("m_dec", np)?;
        tr.v_dec = get("v_dec", np)?;
        tr.code_steps = get("code_steps", meta.n_shapes)?
            .into_iter()
            .map(|v| v as u64)
            .collect();
        tr.step = meta.step;
        Ok(tr)
    }
}
