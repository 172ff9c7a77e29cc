//! Named parameters and buffers, built either from a seeded initialiser or from a checkpoint.
//!
//! Names follow LeRobot's `model.safetensors` (`model.backbone.layer1.0.conv1.weight`, ...). Loading
//! records every missing, unexpected and mis-shaped tensor and reports them all at once, so a bad
//! checkpoint is diagnosed in one go instead of one error per attempt.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Result, TensorProblem};
use crate::rng::Rng;

/// How a freshly created parameter is initialised (PyTorch's defaults, as LeRobot relies on them).
#[derive(Debug, Clone, Copy)]
pub enum Init {
    /// U(-1/sqrt(fan_in), 1/sqrt(fan_in)): torch's default for Linear/Conv weights and biases.
    TorchDefault {
        fan_in: usize,
    },
    /// Xavier/Glorot uniform: U(+-sqrt(6 / (fan_in + fan_out))).
    XavierUniform {
        fan_in: usize,
        fan_out: usize,
    },
    /// Kaiming normal, fan_out mode, ReLU gain: torchvision's ResNet conv init.
    KaimingNormalFanOut {
        fan_out: usize,
    },
    /// N(0, 1): torch's nn.Embedding.
    StandardNormal,
    Constant(f32),
}

impl Init {
    /// A weight matrix's init: Xavier inside LeRobot's transformer, torch's default elsewhere.
    pub fn matrix(fan_in: usize, fan_out: usize, xavier: bool) -> Self {
        if xavier {
            Self::XavierUniform { fan_in, fan_out }
        } else {
            Self::TorchDefault { fan_in }
        }
    }
}

/// Every tensor of a model: trainable parameters (as `Var`s) and fixed buffers.
#[derive(Debug, Default, Clone)]
pub struct ParamStore {
    params: BTreeMap<String, Var>,
    buffers: BTreeMap<String, Tensor>,
}

impl ParamStore {
    pub fn params(&self) -> &BTreeMap<String, Var> {
        &self.params
    }

    pub fn buffers(&self) -> &BTreeMap<String, Tensor> {
        &self.buffers
    }

    /// The parameters an optimiser updates, as (name, var).
    pub fn trainable(&self) -> impl Iterator<Item = (&String, &Var)> {
        self.params.iter()
    }

    pub fn trainable_count(&self) -> usize {
        self.trainable().map(|(_, v)| v.elem_count()).sum()
    }

    /// Parameters per top-level block (`model.<block>...`), for `surgmoe models info`.
    pub fn count_by_block(&self) -> BTreeMap<String, usize> {
        let mut counts = BTreeMap::new();
        for (name, var) in self.trainable() {
            let rest = name.strip_prefix("model.").unwrap_or(name);
            let block = rest.split('.').next().unwrap_or(rest).to_owned();
            *counts.entry(block).or_insert(0) += var.elem_count();
        }
        counts
    }

    /// Every tensor under its checkpoint name.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        let mut all: HashMap<String, Tensor> = self
            .params
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        all.extend(self.buffers.iter().map(|(k, v)| (k.clone(), v.clone())));
        all
    }
}

enum Source {
    Init(Rng),
    Load {
        tensors: HashMap<String, Tensor>,
        used: BTreeSet<String>,
        problems: Vec<TensorProblem>,
    },
}

/// Builds a model's tensors by name; one `Builder` per model construction.
pub struct Builder {
    device: Device,
    store: ParamStore,
    source: Source,
    inference: bool,
}

impl std::fmt::Debug for Builder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Builder")
            .field(
                "tensors",
                &(self.store.params.len() + self.store.buffers.len()),
            )
            .finish()
    }
}

impl Builder {
    pub fn init(seed: u64, device: &Device) -> Self {
        Self {
            device: device.clone(),
            store: ParamStore::default(),
            source: Source::Init(Rng::new(seed)),
            inference: false,
        }
    }

    pub fn load(tensors: HashMap<String, Tensor>, device: &Device) -> Self {
        Self {
            device: device.clone(),
            store: ParamStore::default(),
            source: Source::Load {
                tensors,
                used: BTreeSet::new(),
                problems: Vec::new(),
            },
            inference: false,
        }
    }

    /// Layers built from this builder precompute inference layouts (BN-folded convs, transposed
    /// matrices). Those caches do not follow later changes to the parameters, so a model that is
    /// trained must be built without this, and inference after training uses a fresh snapshot.
    pub fn for_inference(mut self) -> Self {
        self.inference = true;
        self
    }

    pub fn is_inference(&self) -> bool {
        self.inference
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    fn create(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        match &mut self.source {
            Source::Init(rng) => {
                let values = match init {
                    Init::TorchDefault { fan_in } => {
                        let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
                        rng.uniform_vec(n, -bound, bound)
                    }
                    Init::XavierUniform { fan_in, fan_out } => {
                        let bound = (6.0 / (fan_in + fan_out).max(1) as f64).sqrt();
                        rng.uniform_vec(n, -bound, bound)
                    }
                    Init::KaimingNormalFanOut { fan_out } => {
                        rng.normal_vec(n, (2.0 / fan_out.max(1) as f64).sqrt())
                    }
                    Init::StandardNormal => rng.normal_vec(n, 1.0),
                    Init::Constant(value) => vec![value; n],
                };
                Ok(Tensor::from_vec(values, shape, &self.device)?)
            }
            Source::Load {
                tensors,
                used,
                problems,
            } => {
                let zeros = || Tensor::zeros(shape, DType::F32, &self.device);
                let Some(found) = tensors.get(name) else {
                    problems.push(TensorProblem::Missing {
                        name: name.to_owned(),
                        expected: shape.to_vec(),
                    });
                    return Ok(zeros()?);
                };
                used.insert(name.to_owned());
                if found.dims() != shape {
                    problems.push(TensorProblem::Mismatched {
                        name: name.to_owned(),
                        expected: shape.to_vec(),
                        found: found.dims().to_vec(),
                    });
                    return Ok(zeros()?);
                }
                if found.dtype() != DType::F32 {
                    problems.push(TensorProblem::NotF32 {
                        name: name.to_owned(),
                        dtype: format!("{:?}", found.dtype()),
                    });
                    return Ok(zeros()?);
                }
                Ok(found.to_device(&self.device)?)
            }
        }
    }

    /// A trainable parameter.
    pub fn param(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let tensor = self.create(name, shape, init)?;
        let var = Var::from_tensor(&tensor)?;
        let handle = var.as_tensor().clone();
        self.store.params.insert(name.to_owned(), var);
        Ok(handle)
    }

    /// A stored parameter that training leaves unchanged (frozen batch norm, as in LeRobot).
    pub fn frozen(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let tensor = self.create(name, shape, init)?;
        self.store.buffers.insert(name.to_owned(), tensor.clone());
        Ok(tensor)
    }

    /// A stored statistic that training updates itself, not the optimiser (batch norm's running
    /// mean and variance when the norm is trained): a buffer sharing its storage with the
    /// returned `Var`, so `Var::set` changes what the checkpoint saves.
    pub fn running(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Var> {
        let tensor = self.create(name, shape, init)?;
        let var = Var::from_tensor(&tensor)?;
        self.store
            .buffers
            .insert(name.to_owned(), var.as_tensor().clone());
        Ok(var)
    }

    /// A buffer whose value is computed, stored in the checkpoint, and checked on load.
    pub fn computed_buffer(&mut self, name: &str, value: Tensor) -> Result<Tensor> {
        if let Source::Load {
            tensors,
            used,
            problems,
        } = &mut self.source
        {
            match tensors.get(name) {
                None => problems.push(TensorProblem::Missing {
                    name: name.to_owned(),
                    expected: value.dims().to_vec(),
                }),
                Some(found) if found.dims() != value.dims() => {
                    problems.push(TensorProblem::Mismatched {
                        name: name.to_owned(),
                        expected: value.dims().to_vec(),
                        found: found.dims().to_vec(),
                    });
                }
                Some(_) => {}
            }
            used.insert(name.to_owned());
        }
        self.store.buffers.insert(name.to_owned(), value.clone());
        Ok(value)
    }

    /// The finished store, or every problem found while loading.
    pub fn finish(self) -> std::result::Result<ParamStore, Vec<TensorProblem>> {
        match self.source {
            Source::Init(_) => Ok(self.store),
            Source::Load {
                tensors,
                used,
                mut problems,
            } => {
                let mut unexpected: Vec<TensorProblem> = tensors
                    .iter()
                    .filter(|(name, _)| !used.contains(*name))
                    .map(|(name, t)| TensorProblem::Unexpected {
                        name: name.clone(),
                        found: t.dims().to_vec(),
                    })
                    .collect();
                unexpected.sort_by(|a, b| format!("{a}").cmp(&format!("{b}")));
                problems.extend(unexpected);
                if problems.is_empty() {
                    Ok(self.store)
                } else {
                    Err(problems)
                }
            }
        }
    }
}
