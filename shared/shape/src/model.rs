//! A trained shape model: decoder, optional flow, training codes, and its JSON config.
//!
//! On disk, a model `NAME` is two files side by side: `NAME.safetensors` (all tensors, f64,
//! little-endian; names `decoder.{l}.weight` `[n_out, n_in]`, `decoder.{l}.bias` `[n_out]`,
//! `flow.{l}.householder` `[m, 16]`, `flow.{l}.mu` / `flow.{l}.log_s` `[16, K]`, `codes`
//! `[n_shapes, code_dim]`) and `NAME.json` ([`ModelConfig`]: architecture, normalisation and
//! conventions, training provenance). NF models have 16-d codes (the flow's dimension); a
//! DeepSDF model any code dimension up to [`MAX_CODE_DIM`] (the DSP-SLAM baseline: 64).

use crate::decoder::{CODE_DIM, Decoder, MAX_CODE_DIM, N_LAYERS, layer_shapes};
use crate::flow::{Flow, Householder, KernelLayer};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which latent parameterisation a model uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// NF-DeepSDF: z = G_phi(w), fitted over w with a standard normal prior.
    Nf,
    /// The DeepSDF baseline: fitted directly over z with an isotropic Gaussian prior.
    Deepsdf,
}

/// The JSON side of a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Format marker, "nfslam-shape/1".
    pub format: String,
    /// NF or DeepSDF baseline.
    pub kind: ModelKind,
    /// Decoder hidden width.
    pub width: usize,
    /// Latent dimension (16 for NF models; DeepSDF models any up to 256).
    pub code_dim: usize,
    /// Number of decoder layers (always 8).
    pub n_layers: usize,
    /// Layer whose input re-injects `[x, z]`.
    pub skip_layer: usize,
    /// SDF clamp used in training (the decoder is accurate within +-clamp of the surface).
    pub clamp: f64,
    /// Flow `[orthogonal, kernel]` pairs (0 for the baseline).
    pub flow_layers: usize,
    /// Householder reflections per orthogonal layer.
    pub flow_reflections: usize,
    /// Logistic kernels per dimension.
    pub flow_kernels: usize,
    /// RMS of the training codes per dimension (the baseline's prior scale).
    pub code_sigma: f64,
    /// Coordinate conventions of the decoder input, in words.
    pub conventions: String,
    /// Free-form training provenance (seed, data, steps, command).
    pub training: serde_json::Value,
}

/// Errors loading or saving a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// File access failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file content is wrong.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong (missing tensor, wrong shape, NaN, bad JSON field...).
        what: String,
    },
}

/// The conventions string stored in every config.
pub const CONVENTIONS: &str = "decoder input x is in the normalized object frame q = (p - centre) / scale (unit sphere); object frame axes x forward, y down, z left, origin at the bounding-box centre; output is the signed distance in normalized units, negative inside, trained on values clamped to +-clamp";

/// A loaded or trained model.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeModel {
    /// JSON config.
    pub config: ModelConfig,
    /// F_theta.
    pub decoder: Decoder,
    /// G_phi (NF models only).
    pub flow: Option<Flow>,
    /// The per-shape codes learned in training (`n_shapes` codes of `code_dim` values).
    pub codes: Vec<Vec<f64>>,
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl ShapeModel {
    /// Paths of the two files for a base path (extension replaced).
    pub fn paths(base: &Path) -> (PathBuf, PathBuf) {
        (
            base.with_extension("safetensors"),
            base.with_extension("json"),
        )
    }

    /// Writes `base.safetensors` and `base.json` (deterministic bytes).
    pub fn save(&self, base: &Path) -> Result<(), ModelError> {
        let (st, js) = Self::paths(base);
        let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (l, lay) in self.decoder.layers.iter().enumerate() {
            tensors.push((
                format!("decoder.{l}.weight"),
                vec![lay.n_out, lay.n_in],
                f64_bytes(&lay.w),
            ));
            tensors.push((
                format!("decoder.{l}.bias"),
                vec![lay.n_out],
                f64_bytes(&lay.b),
            ));
        }
        if let Some(f) = &self.flow {
            for (l, (h, k)) in f.layers.iter().enumerate() {
                let hv: Vec<f64> = h.vectors.iter().flatten().cloned().collect();
                tensors.push((
                    format!("flow.{l}.householder"),
                    vec![h.vectors.len(), CODE_DIM],
                    f64_bytes(&hv),
                ));
                let kk = k.mu[0].len();
                let mu: Vec<f64> = k.mu.iter().flatten().cloned().collect();
                let ls: Vec<f64> = k.log_s.iter().flatten().cloned().collect();
                tensors.push((format!("flow.{l}.mu"), vec![CODE_DIM, kk], f64_bytes(&mu)));
                tensors.push((
                    format!("flow.{l}.log_s"),
                    vec![CODE_DIM, kk],
                    f64_bytes(&ls),
                ));
            }
        }
        let codes: Vec<f64> = self.codes.iter().flatten().cloned().collect();
        tensors.push((
            "codes".into(),
            vec![self.codes.len(), self.config.code_dim],
            f64_bytes(&codes),
        ));
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
            .iter()
            .map(|(n, s, d)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F64, s.clone(), d)
                        .expect("consistent tensor"),
                )
            })
            .collect();
        let bytes = safetensors::serialize(views, None).map_err(|e| ModelError::Format {
            path: st.clone(),
            what: e.to_string(),
        })?;
        std::fs::write(&st, bytes).map_err(|e| ModelError::Io {
            path: st.clone(),
            source: e,
        })?;
        let json = serde_json::to_string_pretty(&self.config).expect("config serialises");
        std::fs::write(&js, json + "\n").map_err(|e| ModelError::Io {
            path: js.clone(),
            source: e,
        })
    }

    /// Loads `base.safetensors` + `base.json`, checking every shape and value.
    pub fn load(base: &Path) -> Result<ShapeModel, ModelError> {
        let (st, js) = Self::paths(base);
        let text = std::fs::read_to_string(&js).map_err(|e| ModelError::Io {
            path: js.clone(),
            source: e,
        })?;
        let config: ModelConfig = serde_json::from_str(&text).map_err(|e| ModelError::Format {
            path: js.clone(),
            what: format!("bad config: {e}"),
        })?;
        let ferr = |what: String| ModelError::Format {
            path: js.clone(),
            what,
        };
        if config.n_layers != N_LAYERS {
            return Err(ferr(format!(
                "n_layers {} unsupported (expected {N_LAYERS})",
                config.n_layers
            )));
        }
        if config.code_dim == 0 || config.code_dim > MAX_CODE_DIM {
            return Err(ferr(format!(
                "code_dim {} unsupported (1..={MAX_CODE_DIM})",
                config.code_dim
            )));
        }
        if config.kind == ModelKind::Nf && config.code_dim != CODE_DIM {
            return Err(ferr(format!(
                "kind nf needs code_dim {CODE_DIM} (the flow's dimension), got {}",
                config.code_dim
            )));
        }
        if config.kind == ModelKind::Nf && config.flow_layers == 0 {
            return Err(ferr("kind nf needs flow_layers > 0".into()));
        }
        let bytes = std::fs::read(&st).map_err(|e| ModelError::Io {
            path: st.clone(),
            source: e,
        })?;
        let serr = |what: String| ModelError::Format {
            path: st.clone(),
            what,
        };
        let tensors = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| serr(format!("not a safetensors file: {e}")))?;
        let get = |name: &str, shape: &[usize]| -> Result<Vec<f64>, ModelError> {
            let t = tensors
                .tensor(name)
                .map_err(|_| serr(format!("missing tensor {name}")))?;
            if t.dtype() != safetensors::Dtype::F64 {
                return Err(serr(format!(
                    "tensor {name}: dtype {:?}, expected F64",
                    t.dtype()
                )));
            }
            if t.shape() != shape {
                return Err(serr(format!(
                    "tensor {name}: shape {:?}, expected {shape:?}",
                    t.shape()
                )));
            }
            let v: Vec<f64> = t
                .data()
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            if v.iter().any(|x| !x.is_finite()) {
                return Err(serr(format!("tensor {name}: non-finite value")));
            }
            Ok(v)
        };
        let mut params = Vec::new();
        let cd = config.code_dim;
        for (l, (i, o)) in layer_shapes(config.width, cd).into_iter().enumerate() {
            params.push((
                get(&format!("decoder.{l}.weight"), &[o, i])?,
                get(&format!("decoder.{l}.bias"), &[o])?,
            ));
        }
        let decoder = Decoder::from_layers(config.width, cd, params).map_err(serr)?;
        let flow = if config.kind == ModelKind::Nf {
            let mut layers = Vec::new();
            for l in 0..config.flow_layers {
                let m = config.flow_reflections;
                let kk = config.flow_kernels;
                let hv = get(&format!("flow.{l}.householder"), &[m, CODE_DIM])?;
                let mu = get(&format!("flow.{l}.mu"), &[CODE_DIM, kk])?;
                let ls = get(&format!("flow.{l}.log_s"), &[CODE_DIM, kk])?;
                let vectors = hv
                    .chunks_exact(CODE_DIM)
                    .map(|c| {
                        let mut v = [0.0; CODE_DIM];
                        v.copy_from_slice(c);
                        v
                    })
                    .collect::<Vec<_>>();
                if vectors.iter().any(|v| v.iter().all(|&x| x == 0.0)) {
                    return Err(serr(format!(
                        "flow.{l}.householder: zero reflection vector"
                    )));
                }
                layers.push((
                    Householder { vectors },
                    KernelLayer {
                        mu: mu.chunks_exact(kk).map(|c| c.to_vec()).collect(),
                        log_s: ls.chunks_exact(kk).map(|c| c.to_vec()).collect(),
                    },
                ));
            }
            Some(Flow { layers })
        } else {
            None
        };
        let n_codes = tensors
            .tensor("codes")
            .map_err(|_| serr("missing tensor codes".into()))?
            .shape()
            .first()
            .copied()
            .unwrap_or(0);
        let codes = get("codes", &[n_codes, cd])?
            .chunks_exact(cd)
            .map(|c| c.to_vec())
            .collect();
        Ok(ShapeModel {
            config,
            decoder,
            flow,
            codes,
        })
    }

    /// The code dimension.
    pub fn code_dim(&self) -> usize {
        self.decoder.code_dim
    }

    /// z for a latent: G_phi(w) for NF models, the latent itself for the baseline.
    ///
    /// Panics if `latent` does not have the model's code dimension.
    pub fn latent_to_code(&self, latent: &[f64]) -> Vec<f64> {
        assert_eq!(
            latent.len(),
            self.code_dim(),
            "latent of the wrong dimension"
        );
        match &self.flow {
            Some(f) => {
                let w: &[f64; CODE_DIM] = latent.try_into().expect("NF latent is 16-d");
                f.forward(w).to_vec()
            }
            None => latent.to_vec(),
        }
    }

    /// The default NF model shipped in `shared/shape/weights/`.
    pub fn default_nf_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/nf")
    }

    /// The default DeepSDF baseline shipped in `shared/shape/weights/`.
    pub fn default_deepsdf_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/deepsdf")
    }

    /// The 64-d DeepSDF model of the DSP-SLAM baseline shipped in `shared/shape/weights/`.
    pub fn default_deepsdf64_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/deepsdf64")
    }
}
