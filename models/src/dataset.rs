//! LeRobotDataset v3.0: the reader and the writer (`meta/info.json`, `meta/stats.json`,
//! `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`, `data/chunk-000/file-000.parquet`).
//!
//! Features: `observation.images.left` / `.right` (dtype image: a struct {bytes, path} with the PNG
//! embedded), `action` (dx, dy, dz, gripper), `observation.state` (tip position in the camera frame,
//! gripper), `phase` (0..4), and LeRobot's `timestamp`, `frame_index`, `episode_index`, `index`,
//! `task_index`. Every problem with a directory names the file it is in.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use image::RgbImage;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::error::{ModelError, Result};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const LEFT: &str = "observation.images.left";
pub const RIGHT: &str = "observation.images.right";
pub const ACTION: &str = "action";
pub const STATE: &str = "observation.state";
pub const PHASE: &str = "phase";
pub const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
pub const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
pub const TASKS_FILE: &str = "meta/tasks.parquet";
pub const INFO_FILE: &str = "meta/info.json";
pub const STATS_FILE: &str = "meta/stats.json";
/// (dx, dy, dz, gripper)
pub const ACTION_DIM: usize = 4;

fn bad(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Dataset {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// One recorded frame.
#[derive(Debug, Clone)]
pub struct FrameRecord {
    pub left: RgbImage,
    pub right: RgbImage,
    /// Commanded tip delta in the camera frame (m) and gripper command (0 open, 1 closed).
    pub action: [f32; ACTION_DIM],
    /// Tip position in the camera frame (m) and gripper state; recorded, never fed to the policy.
    pub state: [f32; ACTION_DIM],
    pub phase: u8,
}

/// The parts of `meta/info.json` the reader needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub codebase_version: String,
    pub fps: u32,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    pub features: BTreeMap<String, Value>,
}

/// Per-feature statistics as in `meta/stats.json` (vectors; images per channel).
#[derive(Debug, Clone, Default)]
pub struct FeatureStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub count: u64,
}

#[derive(Debug, Clone, Default)]
struct Accumulator {
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    count: u64,
}

impl Accumulator {
    fn ensure(&mut self, n: usize) {
        if self.sum.is_empty() {
            (self.sum, self.sum_sq) = (vec![0.0; n], vec![0.0; n]);
            (self.min, self.max) = (vec![f64::INFINITY; n], vec![f64::NEG_INFINITY; n]);
        }
    }

    fn add(&mut self, values: &[f64]) {
        self.ensure(values.len());
        for (i, v) in values.iter().enumerate() {
            self.sum[i] += v;
            self.sum_sq[i] += v * v;
            self.min[i] = self.min[i].min(*v);
            self.max[i] = self.max[i].max(*v);
        }
        self.count += 1;
    }

    fn add_image(&mut self, image: &RgbImage) {
        let mut sum = [0f64; 3];
        let mut sum_sq = [0f64; 3];
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for px in image.pixels() {
            for c in 0..3 {
                let v = f64::from(px[c]) / 255.0;
                sum[c] += v;
                sum_sq[c] += v * v;
                min[c] = min[c].min(v);
                max[c] = max[c].max(v);
            }
        }
        let n = f64::from(image.width() * image.height()).max(1.0);
        self.ensure(3);
        for c in 0..3 {
            self.sum[c] += sum[c] / n;
            self.sum_sq[c] += sum_sq[c] / n;
            self.min[c] = self.min[c].min(min[c]);
            self.max[c] = self.max[c].max(max[c]);
        }
        self.count += 1;
    }

    fn finish(&self) -> FeatureStats {
        let n = (self.count as f64).max(1.0);
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| (sq / n - m * m).max(0.0).sqrt())
            .collect();
        FeatureStats {
            mean,
            std,
            min: self.min.clone(),
            max: self.max.clone(),
            count: self.count,
        }
    }
}

fn stats_json(stats: &FeatureStats, image: bool) -> Value {
    let wrap = |v: &[f64]| -> Value {
        if image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    };
    json!({ "mean": wrap(&stats.mean), "std": wrap(&stats.std), "min": wrap(&stats.min), "max": wrap(&stats.max), "count": [stats.count] })
}

fn flatten_numbers(value: &Value, out: &mut Vec<f64>) {
    match value {
        Value::Array(items) => items.iter().for_each(|v| flatten_numbers(v, out)),
        Value::Number(n) => out.extend(n.as_f64()),
        _ => {}
    }
}

/// Writes a dataset; frames are held until `finish` (datasets here are small: PNGs at low resolution).
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    fps: u32,
    task: String,
    size: Option<(u32, u32)>,
    episodes: Vec<(usize, usize)>,
    left: Vec<Vec<u8>>,
    right: Vec<Vec<u8>>,
    actions: Vec<f32>,
    states: Vec<f32>,
    phases: Vec<i64>,
    episode_of: Vec<i64>,
    frame_of: Vec<i64>,
    stats: BTreeMap<&'static str, Accumulator>,
}

fn png(image: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| ModelError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(bytes)
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    }
    let tmp = path.with_extension("parquet.tmp");
    let file = File::create(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
    let props = parquet::file::properties::WriterProperties::builder()
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), Some(props))
        .map_err(|e| bad(path, e.to_string()))?;
    writer.write(batch).map_err(|e| bad(path, e.to_string()))?;
    writer.close().map_err(|e| bad(path, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::io(path, e))
}

fn fixed_list(values: Vec<f32>, width: usize) -> Result<ArrayRef> {
    let field = Arc::new(Field::new("item", DataType::Float32, true));
    let array = FixedSizeListArray::try_new(
        field,
        width as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )
    .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    Ok(Arc::new(array))
}

fn image_struct(pngs: &[Vec<u8>]) -> Result<ArrayRef> {
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(
        pngs.iter().map(Vec::as_slice),
    ));
    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; pngs.len()]));
    Ok(Arc::new(
        StructArray::try_new(fields, vec![bytes, paths], None)
            .map_err(|e| ModelError::InvalidInput(e.to_string()))?,
    ))
}

fn batch(columns: Vec<(&str, ArrayRef)>) -> Result<RecordBatch> {
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, a)| Field::new(*name, a.data_type().clone(), true))
        .collect();
    RecordBatch::try_new(
        Arc::new(Schema::new(fields)),
        columns.into_iter().map(|(_, a)| a).collect(),
    )
    .map_err(|e| ModelError::InvalidInput(e.to_string()))
}

impl DatasetWriter {
    pub fn create(root: &Path, fps: u32, task: &str) -> Result<Self> {
        if root.join(INFO_FILE).exists() {
            return Err(bad(&root.join(INFO_FILE), "a dataset already exists here"));
        }
        std::fs::create_dir_all(root).map_err(|e| ModelError::io(root, e))?;
        Ok(Self {
            root: root.to_owned(),
            fps,
            task: task.to_owned(),
            size: None,
            episodes: Vec::new(),
            left: Vec::new(),
            right: Vec::new(),
            actions: Vec::new(),
            states: Vec::new(),
            phases: Vec::new(),
            episode_of: Vec::new(),
            frame_of: Vec::new(),
            stats: BTreeMap::new(),
        })
    }

    pub fn add_episode(&mut self, frames: &[FrameRecord]) -> Result<()> {
        if frames.is_empty() {
            return Err(ModelError::InvalidInput(
                "an episode needs at least one frame".into(),
            ));
        }
        let episode = self.episodes.len() as i64;
        let from = self.phases.len();
        for (i, frame) in frames.iter().enumerate() {
            let size = frame.left.dimensions();
            if frame.right.dimensions() != size || *self.size.get_or_insert(size) != size {
                return Err(ModelError::InvalidInput(format!(
                    "frame {i}: every image must be {:?}",
                    self.size
                )));
            }
            if frame
                .action
                .iter()
                .chain(&frame.state)
                .any(|v| !v.is_finite())
                || usize::from(frame.phase) >= surgmoe_shared::NUM_PHASES
            {
                return Err(ModelError::InvalidInput(format!(
                    "frame {i}: non-finite action/state or phase out of range"
                )));
            }
            self.left.push(png(&frame.left)?);
            self.right.push(png(&frame.right)?);
            self.actions.extend(frame.action);
            self.states.extend(frame.state);
            self.phases.push(i64::from(frame.phase));
            self.episode_of.push(episode);
            self.frame_of.push(i as i64);
            let stats = &mut self.stats;
            stats.entry(LEFT).or_default().add_image(&frame.left);
            stats.entry(RIGHT).or_default().add_image(&frame.right);
            stats
                .entry(ACTION)
                .or_default()
                .add(&frame.action.map(f64::from));
            stats
                .entry(STATE)
                .or_default()
                .add(&frame.state.map(f64::from));
            stats
                .entry(PHASE)
                .or_default()
                .add(&[f64::from(frame.phase)]);
        }
        self.episodes.push((from, self.phases.len()));
        Ok(())
    }

    /// Writes every file; the dataset is complete (and loadable by LeRobot) afterwards.
    pub fn finish(self) -> Result<PathBuf> {
        let (w, h) = self
            .size
            .ok_or_else(|| ModelError::InvalidInput("no episodes were added".into()))?;
        let n = self.phases.len();
        let fps = self.fps;
        let data = batch(vec![
            (LEFT, image_struct(&self.left)?),
            (RIGHT, image_struct(&self.right)?),
            (ACTION, fixed_list(self.actions.clone(), ACTION_DIM)?),
            (STATE, fixed_list(self.states.clone(), ACTION_DIM)?),
            (
                PHASE,
                Arc::new(Int64Array::from(self.phases.clone())) as ArrayRef,
            ),
            (
                "timestamp",
                Arc::new(Float32Array::from(
                    self.frame_of
                        .iter()
                        .map(|f| *f as f32 / fps as f32)
                        .collect::<Vec<_>>(),
                )),
            ),
            (
                "frame_index",
                Arc::new(Int64Array::from(self.frame_of.clone())),
            ),
            (
                "episode_index",
                Arc::new(Int64Array::from(self.episode_of.clone())),
            ),
            (
                "index",
                Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>())),
            ),
            ("task_index", Arc::new(Int64Array::from(vec![0i64; n]))),
        ])?;
        write_parquet(&self.root.join(DATA_FILE), &data)?;

        let e = self.episodes.len();
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for _ in 0..e {
            tasks.values().append_value(&self.task);
            tasks.append(true);
        }
        let zeros = || Arc::new(Int64Array::from(vec![0i64; e])) as ArrayRef;
        let episodes = batch(vec![
            (
                "episode_index",
                Arc::new(Int64Array::from((0..e as i64).collect::<Vec<_>>())) as ArrayRef,
            ),
            ("tasks", Arc::new(tasks.finish())),
            (
                "length",
                Arc::new(Int64Array::from(
                    self.episodes
                        .iter()
                        .map(|(a, b)| (b - a) as i64)
                        .collect::<Vec<_>>(),
                )),
            ),
            ("data/chunk_index", zeros()),
            ("data/file_index", zeros()),
            (
                "dataset_from_index",
                Arc::new(Int64Array::from(
                    self.episodes
                        .iter()
                        .map(|(a, _)| *a as i64)
                        .collect::<Vec<_>>(),
                )),
            ),
            (
                "dataset_to_index",
                Arc::new(Int64Array::from(
                    self.episodes
                        .iter()
                        .map(|(_, b)| *b as i64)
                        .collect::<Vec<_>>(),
                )),
            ),
            ("meta/episodes/chunk_index", zeros()),
            ("meta/episodes/file_index", zeros()),
        ])?;
        write_parquet(&self.root.join(EPISODES_FILE), &episodes)?;

        // pandas stores the task strings as the frame's index; LeRobot reads them back from it.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "surgmoe", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3"
        });
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ])
        .with_metadata([("pandas".to_owned(), pandas.to_string())].into());
        let tasks = RecordBatch::try_new(
            Arc::new(schema),
            vec![
                Arc::new(Int64Array::from(vec![0i64])),
                Arc::new(StringArray::from(vec![self.task.as_str()])),
            ],
        )
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        write_parquet(&self.root.join(TASKS_FILE), &tasks)?;

        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        let image =
            json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
        let info = json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "ur5e",
            "fps": fps,
            "total_episodes": e,
            "total_frames": n,
            "total_tasks": 1,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "splits": {"train": format!("0:{e}")},
            "features": {
                LEFT: image,
                RIGHT: image,
                ACTION: {"dtype": "float32", "shape": [ACTION_DIM], "names": ["dx", "dy", "dz", "gripper"]},
                STATE: {"dtype": "float32", "shape": [ACTION_DIM], "names": ["x", "y", "z", "gripper"]},
                PHASE: scalar("int64"),
                "timestamp": scalar("float32"),
                "frame_index": scalar("int64"),
                "episode_index": scalar("int64"),
                "index": scalar("int64"),
                "task_index": scalar("int64"),
            }
        });
        let write_json = |file: &str, value: &Value| -> Result<()> {
            let path = self.root.join(file);
            let text =
                serde_json::to_string_pretty(value).map_err(|e| bad(&path, e.to_string()))?;
            std::fs::write(&path, text).map_err(|e| ModelError::io(&path, e))
        };
        let stats: serde_json::Map<String, Value> = self
            .stats
            .iter()
            .map(|(k, acc)| {
                (
                    (*k).to_owned(),
                    stats_json(&acc.finish(), *k == LEFT || *k == RIGHT),
                )
            })
            .collect();
        write_json(STATS_FILE, &Value::Object(stats))?;
        // info.json last: its presence marks a complete dataset.
        write_json(INFO_FILE, &info)?;
        Ok(self.root)
    }
}

/// One frame while reading: (index, action, state, phase, episode, frame, left PNG, right PNG).
type Row = (i64, [f32; 4], [f32; 4], u8, i64, i64, Vec<u8>, Vec<u8>);

/// A dataset in memory: per-frame columns plus the embedded (still encoded) images.
#[derive(Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    /// (first frame, one past the last frame) per episode, in episode order.
    pub episodes: Vec<(usize, usize)>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub states: Vec<[f32; ACTION_DIM]>,
    pub phases: Vec<u8>,
    pub episode_of: Vec<usize>,
    left: Vec<Vec<u8>>,
    right: Vec<Vec<u8>>,
    pub stats: BTreeMap<String, FeatureStats>,
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| ModelError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, format!("not a readable parquet file: {e}")))?
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    reader
        .map(|b| b.map_err(|e| bad(path, format!("corrupt parquet data: {e}"))))
        .collect()
}

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| bad(path, format!("no column {name:?}")))
}

fn integers(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<i64>> {
    let values: Vec<i64> = if let Some(a) = array.as_primitive_opt::<Int64Type>() {
        a.iter().map(|v| v.unwrap_or(-1)).collect()
    } else if let Some(a) = array.as_primitive_opt::<Int32Type>() {
        a.iter().map(|v| v.map_or(-1, i64::from)).collect()
    } else {
        return Err(bad(
            path,
            format!(
                "column {name:?} is {}, expected integers",
                array.data_type()
            ),
        ));
    };
    if array.null_count() > 0 {
        return Err(bad(path, format!("column {name:?} has missing values")));
    }
    Ok(values)
}

fn floats(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<f32>> {
    if let Some(a) = array.as_primitive_opt::<Float32Type>() {
        Ok(a.values().to_vec())
    } else if let Some(a) = array.as_primitive_opt::<Float64Type>() {
        Ok(a.values().iter().map(|v| *v as f32).collect())
    } else {
        Err(bad(
            path,
            format!(
                "column {name:?} holds {}, expected floats",
                array.data_type()
            ),
        ))
    }
}

fn vectors(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<[f32; ACTION_DIM]>> {
    let (values, widths): (ArrayRef, Vec<usize>) =
        if let Some(list) = array.as_fixed_size_list_opt() {
            (
                list.values().clone(),
                vec![list.value_length() as usize; list.len()],
            )
        } else if let Some(list) = array.as_list_opt::<i32>() {
            (
                list.values().clone(),
                list.offsets()
                    .windows(2)
                    .map(|w| (w[1] - w[0]) as usize)
                    .collect(),
            )
        } else {
            return Err(bad(
                path,
                format!(
                    "column {name:?} is {}, expected a list of floats",
                    array.data_type()
                ),
            ));
        };
    if widths.iter().any(|w| *w != ACTION_DIM) {
        return Err(bad(
            path,
            format!("column {name:?} must hold {ACTION_DIM} values per frame"),
        ));
    }
    let flat = floats(&values, name, path)?;
    if flat.iter().any(|v| !v.is_finite()) {
        return Err(bad(
            path,
            format!("column {name:?} holds non-finite values"),
        ));
    }
    Ok(flat
        .chunks_exact(ACTION_DIM)
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect())
}

fn images(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<Vec<u8>>> {
    let s = array
        .as_struct_opt()
        .ok_or_else(|| bad(path, format!("column {name:?} is not an image struct")))?;
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| bad(path, format!("column {name:?} has no bytes field")))?;
    let bytes = bytes
        .as_binary_opt::<i32>()
        .ok_or_else(|| bad(path, format!("{name:?}.bytes is not binary")))?;
    if bytes.null_count() > 0 {
        return Err(bad(
            path,
            format!("column {name:?} has frames without embedded image bytes"),
        ));
    }
    Ok(bytes
        .iter()
        .map(|b| b.unwrap_or_default().to_vec())
        .collect())
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Self> {
        let info_path = root.join(INFO_FILE);
        let text =
            std::fs::read_to_string(&info_path).map_err(|e| ModelError::io(&info_path, e))?;
        let info: DatasetInfo =
            serde_json::from_str(&text).map_err(|e| bad(&info_path, e.to_string()))?;
        if info.codebase_version != CODEBASE_VERSION {
            return Err(bad(
                &info_path,
                format!(
                    "codebase_version {} is not {CODEBASE_VERSION}",
                    info.codebase_version
                ),
            ));
        }
        for feature in [LEFT, RIGHT, ACTION, PHASE] {
            if !info.features.contains_key(feature) {
                return Err(bad(&info_path, format!("feature {feature:?} is missing")));
            }
        }
        let mut data_files: Vec<PathBuf> = Vec::new();
        let data_dir = root.join("data");
        let chunks = std::fs::read_dir(&data_dir).map_err(|e| ModelError::io(&data_dir, e))?;
        for chunk in chunks.flatten() {
            if let Ok(files) = std::fs::read_dir(chunk.path()) {
                data_files.extend(
                    files
                        .flatten()
                        .map(|f| f.path())
                        .filter(|p| p.extension().is_some_and(|e| e == "parquet")),
                );
            }
        }
        data_files.sort();
        if data_files.is_empty() {
            return Err(bad(&data_dir, "no data/chunk-*/file-*.parquet files"));
        }
        let mut rows: Vec<Row> = Vec::new();
        for path in &data_files {
            for b in read_batches(path)? {
                let index = integers(column(&b, "index", path)?, "index", path)?;
                let episode = integers(column(&b, "episode_index", path)?, "episode_index", path)?;
                let frame = integers(column(&b, "frame_index", path)?, "frame_index", path)?;
                let phase = integers(column(&b, PHASE, path)?, PHASE, path)?;
                let action = vectors(column(&b, ACTION, path)?, ACTION, path)?;
                let state = match b.column_by_name(STATE) {
                    Some(col) => vectors(col, STATE, path)?,
                    None => vec![[0.0; 4]; b.num_rows()],
                };
                let left = images(column(&b, LEFT, path)?, LEFT, path)?;
                let right = images(column(&b, RIGHT, path)?, RIGHT, path)?;
                for (i, (l, r)) in left.into_iter().zip(right).enumerate() {
                    let p = u8::try_from(phase[i])
                        .ok()
                        .filter(|p| usize::from(*p) < surgmoe_shared::NUM_PHASES);
                    let p = p.ok_or_else(|| {
                        bad(path, format!("row {i}: phase {} is not 0..4", phase[i]))
                    })?;
                    rows.push((index[i], action[i], state[i], p, episode[i], frame[i], l, r));
                }
            }
        }
        rows.sort_by_key(|r| (r.4, r.5));
        if rows.len() != info.total_frames {
            return Err(bad(
                &info_path,
                format!(
                    "total_frames is {}, the data files hold {}",
                    info.total_frames,
                    rows.len()
                ),
            ));
        }
        let mut episodes: Vec<(usize, usize)> = Vec::new();
        let mut episode_of = Vec::with_capacity(rows.len());
        for (i, row) in rows.iter().enumerate() {
            if i == 0 || row.4 != rows[i - 1].4 {
                episodes.push((i, i + 1));
            } else if let Some(last) = episodes.last_mut() {
                last.1 = i + 1;
            }
            episode_of.push(episodes.len() - 1);
        }
        let episodes_path = root.join(EPISODES_FILE);
        if !episodes_path.exists() {
            return Err(bad(
                &episodes_path,
                "missing (every v3.0 dataset has episode metadata)",
            ));
        }
        let mut listed = 0;
        for b in read_batches(&episodes_path)? {
            listed += integers(
                column(&b, "episode_index", &episodes_path)?,
                "episode_index",
                &episodes_path,
            )?
            .len();
        }
        if listed != episodes.len() || info.total_episodes != episodes.len() {
            return Err(bad(
                &episodes_path,
                format!(
                    "{listed} episodes listed, info.json says {}, the data holds {}",
                    info.total_episodes,
                    episodes.len()
                ),
            ));
        }
        let mut stats = BTreeMap::new();
        let stats_path = root.join(STATS_FILE);
        if let Ok(text) = std::fs::read_to_string(&stats_path) {
            let value: Value =
                serde_json::from_str(&text).map_err(|e| bad(&stats_path, e.to_string()))?;
            if let Value::Object(map) = value {
                for (feature, s) in map {
                    let get = |k: &str| {
                        let mut v = Vec::new();
                        flatten_numbers(&s[k], &mut v);
                        v
                    };
                    let count = get("count").first().copied().unwrap_or(0.0) as u64;
                    stats.insert(
                        feature,
                        FeatureStats {
                            mean: get("mean"),
                            std: get("std"),
                            min: get("min"),
                            max: get("max"),
                            count,
                        },
                    );
                }
            }
        }
        let mut actions = Vec::with_capacity(rows.len());
        let mut states = Vec::with_capacity(rows.len());
        let mut phases = Vec::with_capacity(rows.len());
        let mut left = Vec::with_capacity(rows.len());
        let mut right = Vec::with_capacity(rows.len());
        for (_, a, s, p, _, _, l, r) in rows {
            actions.push(a);
            states.push(s);
            phases.push(p);
            left.push(l);
            right.push(r);
        }
        Ok(Self {
            root: root.to_owned(),
            info,
            episodes,
            actions,
            states,
            phases,
            episode_of,
            left,
            right,
            stats,
        })
    }

    pub fn len(&self) -> usize {
        self.phases.len()
    }

    /// Every frame index of the given episodes, in order.
    pub fn frames_of(&self, episodes: &[usize]) -> Vec<usize> {
        episodes
            .iter()
            .flat_map(|&e| self.episodes[e].0..self.episodes[e].1)
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.phases.is_empty()
    }

    /// Decodes frame `i`'s stereo pair.
    pub fn images(&self, i: usize) -> Result<(RgbImage, RgbImage)> {
        let decode = |bytes: &[u8], eye: &str| -> Result<RgbImage> {
            image::load_from_memory(bytes)
                .map(|img| img.to_rgb8())
                .map_err(|e| bad(&self.root.join(DATA_FILE), format!("frame {i} {eye}: {e}")))
        };
        Ok((
            decode(&self.left[i], "left")?,
            decode(&self.right[i], "right")?,
        ))
    }

    /// Image size (height, width) declared in info.json.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        let shape = self.info.features.get(LEFT)?.get("shape")?.as_array()?;
        Some((
            shape.first()?.as_u64()? as usize,
            shape.get(1)?.as_u64()? as usize,
        ))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn frames(episode: usize, len: usize) -> Vec<FrameRecord> {
        (0..len)
            .map(|t| {
                let shade = (t * 20 + episode * 7) as u8;
                FrameRecord {
                    left: RgbImage::from_pixel(8, 6, image::Rgb([shade, 10, 20])),
                    right: RgbImage::from_pixel(8, 6, image::Rgb([10, shade, 30])),
                    action: [
                        t as f32 * 0.001,
                        -0.002,
                        0.0005 * episode as f32,
                        f32::from(t > 2),
                    ],
                    state: [0.01, 0.02, 0.1 + t as f32 * 0.001, f32::from(t > 2)],
                    phase: (t * 5 / len) as u8,
                }
            })
            .collect()
    }

    #[test]
    fn write_then_read_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut writer = DatasetWriter::create(&root, 30, "grasp and retract the bowel").unwrap();
        writer.add_episode(&frames(0, 5)).unwrap();
        writer.add_episode(&frames(1, 7)).unwrap();
        writer.finish().unwrap();
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.len(), 12);
        assert_eq!(ds.episodes, vec![(0, 5), (5, 12)]);
        assert_eq!(ds.actions[6], frames(1, 7)[1].action);
        assert_eq!(ds.phases[11], frames(1, 7)[6].phase);
        let (l, r) = ds.images(6).unwrap();
        assert_eq!(l, frames(1, 7)[1].left);
        assert_eq!(r, frames(1, 7)[1].right);
        assert_eq!(ds.image_size(), Some((6, 8)));
        let action = &ds.stats[ACTION];
        assert_eq!(action.count, 12);
        assert!((action.mean[1] + 0.002).abs() < 1e-9);
        assert_eq!(ds.stats[LEFT].mean.len(), 3);
        assert!(
            DatasetWriter::create(&root, 30, "again").is_err(),
            "never overwrites a dataset"
        );
    }

    #[test]
    fn broken_directories_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut writer = DatasetWriter::create(&root, 30, "t").unwrap();
        writer.add_episode(&frames(0, 4)).unwrap();
        writer.finish().unwrap();
        let data = root.join(DATA_FILE);
        let bytes = std::fs::read(&data).unwrap();
        std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
        let err = Dataset::open(&root).unwrap_err().to_string();
        assert!(err.contains("file-000.parquet"), "{err}");
        std::fs::write(&data, &bytes).unwrap();
        std::fs::remove_file(root.join(EPISODES_FILE)).unwrap();
        let err = Dataset::open(&root).unwrap_err().to_string();
        assert!(err.contains("meta/episodes"), "{err}");
        std::fs::write(root.join(INFO_FILE), "{").unwrap();
        let err = Dataset::open(&root).unwrap_err().to_string();
        assert!(err.contains("info.json"), "{err}");
        let err = Dataset::open(&dir.path().join("nothing"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nothing/meta/info.json"), "{err}");
    }
}
