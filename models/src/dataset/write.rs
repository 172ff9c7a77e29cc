//! The writer: episodes staged in batches, committed atomically, data files split by size.
//!
//! An open episode lives in `.staging/episode-NNNNNN/` as complete parquet files of
//! `batch_frames` frames each (written to a temporary name, then renamed), so a process killed
//! mid-episode loses at most the batch it was filling. Ending the episode commits it: its rows are
//! appended to the newest data file (or start a new one past `data_file_bytes`), then the episode
//! metadata, the statistics and `info.json` are rewritten. A journal and `.prev` links of the
//! files a commit replaces let [`DatasetWriter::open`] roll an interrupted commit back and redo
//! it; until then LeRobot still sees the dataset as it was before the commit.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use image::RgbImage;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::read::{EpisodeMeta, read_episodes, row_count};
use super::{
    ACTION, ACTION_DIM, Accumulator, CHUNKS_SIZE, CODEBASE_VERSION, EPISODES_FILE, FrameRecord,
    INFO_FILE, LEFT, PHASE, RIGHT, STAGING_DIR, STATE, STATS_FILE, TASKS_FILE, bad, data_file,
    read_info, read_stats, stats_json,
};
use crate::error::{ModelError, Result};

/// An extra per-frame float vector (a recording's predicted chunk, probabilities, …).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtraFeature {
    pub name: String,
    /// One name per value; the vector's width.
    pub names: Vec<String>,
}

impl ExtraFeature {
    pub fn new(name: &str, names: impl IntoIterator<Item = String>) -> Self {
        ExtraFeature {
            name: name.to_owned(),
            names: names.into_iter().collect(),
        }
    }

    pub fn width(&self) -> usize {
        self.names.len()
    }
}

/// How a dataset is written.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub fps: u32,
    pub task: String,
    /// A data file takes no more episodes once it is this large (LeRobot: 100 MB).
    pub data_file_bytes: u64,
    /// Frames per staged batch and per row group: what a crash may lose, and what the reader
    /// decodes to reach one frame.
    pub batch_frames: usize,
    /// Image statistics from every n-th frame (LeRobot samples images for its statistics too).
    pub image_stats_every: usize,
    pub extras: Vec<ExtraFeature>,
    /// Extra image features (e.g. a recording's display view), each of its own size, after the
    /// two eyes: every frame carries one image for each.
    pub extra_images: Vec<String>,
}

impl WriterOptions {
    pub fn new(fps: u32, task: &str) -> Self {
        WriterOptions {
            fps,
            task: task.to_owned(),
            data_file_bytes: 100 * 1024 * 1024,
            batch_frames: 30,
            image_stats_every: 1,
            extras: Vec::new(),
            extra_images: Vec::new(),
        }
    }
}

/// A frame whose images are already encoded (PNG or JPEG, as the stream has them).
#[derive(Debug, Clone)]
pub struct EncodedFrame {
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    /// (width, height) of both images.
    pub size: (u32, u32),
    pub action: [f32; ACTION_DIM],
    pub state: [f32; ACTION_DIM],
    pub phase: u8,
    /// The extra features' values, concatenated in the order the options declare them.
    pub extras: Vec<f32>,
    /// One encoded image and its (width, height) for each of the options' `extra_images`.
    pub extra_images: Vec<(Vec<u8>, (u32, u32))>,
}

/// An episode that [`DatasetWriter::open`] found staged and committed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecoveredEpisode {
    pub episode_index: usize,
    pub frames: usize,
}

pub fn encode_png(image: &RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| ModelError::InvalidInput(format!("cannot encode PNG: {e}")))?;
    Ok(bytes)
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ModelError + '_ {
    move |e| ModelError::io(path, e)
}

/// Writes `bytes` to `path` through a temporary file and a rename.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let tmp = tmp_path(path);
    fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    File::open(&tmp)
        .and_then(|f| f.sync_data())
        .map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

fn prev_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".prev");
    path.with_file_name(name)
}

fn image_field(name: &str) -> Field {
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    Field::new(name, DataType::Struct(fields), true)
}

/// A float vector column; one of width 1 is a plain float column, as LeRobot reads shape [1].
fn vector_field(name: &str, width: usize) -> Field {
    if width == 1 {
        return Field::new(name, DataType::Float32, true);
    }
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Field::new(name, DataType::FixedSizeList(item, width as i32), true)
}

/// The data files' schema: the same for every batch, staged or committed.
fn data_schema(extras: &[ExtraFeature], extra_images: &[String]) -> SchemaRef {
    let mut fields = vec![
        image_field(super::LEFT),
        image_field(super::RIGHT),
        vector_field(ACTION, ACTION_DIM),
        vector_field(STATE, ACTION_DIM),
        Field::new(PHASE, DataType::Int64, true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ];
    fields.extend(extras.iter().map(|e| vector_field(&e.name, e.width())));
    fields.extend(extra_images.iter().map(|name| image_field(name)));
    Arc::new(Schema::new(fields))
}

fn fixed_list(values: Vec<f32>, width: usize) -> Result<ArrayRef> {
    if width == 1 {
        return Ok(Arc::new(Float32Array::from(values)));
    }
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

fn image_struct(images: &[Vec<u8>]) -> Result<ArrayRef> {
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(
        images.iter().map(Vec::as_slice),
    ));
    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; images.len()]));
    Ok(Arc::new(
        StructArray::try_new(fields, vec![bytes, paths], None)
            .map_err(|e| ModelError::InvalidInput(e.to_string()))?,
    ))
}

fn parquet_writer(path: &Path, schema: SchemaRef) -> Result<ArrowWriter<File>> {
    let file = File::create(path).map_err(io_err(path))?;
    let props = parquet::file::properties::WriterProperties::builder()
        .set_compression(parquet::basic::Compression::SNAPPY)
        .build();
    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| bad(path, e.to_string()))
}

/// Writes `batches` to `path` (through a temporary file), one row group each.
fn write_parquet(
    path: &Path,
    schema: SchemaRef,
    batches: impl IntoIterator<Item = Result<RecordBatch>>,
) -> Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let tmp = tmp_path(path);
    let mut writer = parquet_writer(&tmp, schema)?;
    for batch in batches {
        writer
            .write(&batch?)
            .map_err(|e| bad(path, e.to_string()))?;
        writer.flush().map_err(|e| bad(path, e.to_string()))?;
    }
    let file = writer.into_inner().map_err(|e| bad(path, e.to_string()))?;
    file.sync_data().map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))
}

/// The batches of a parquet file, read `rows` at a time.
fn batches_of(path: &Path, rows: usize) -> Result<impl Iterator<Item = Result<RecordBatch>>> {
    let file = File::open(path).map_err(io_err(path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| bad(path, format!("not a readable parquet file: {e}")))?
        .with_batch_size(rows.max(1))
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    let path = path.to_owned();
    Ok(reader.map(move |b| b.map_err(|e| bad(&path, format!("corrupt parquet data: {e}")))))
}

/// Frames of the open episode not yet staged.
#[derive(Debug, Default)]
struct Pending {
    left: Vec<Vec<u8>>,
    right: Vec<Vec<u8>>,
    actions: Vec<f32>,
    states: Vec<f32>,
    phases: Vec<i64>,
    extras: Vec<f32>,
    /// Per extra image feature, its images.
    extra_images: Vec<Vec<Vec<u8>>>,
}

#[derive(Debug)]
struct OpenEpisode {
    index: usize,
    dir: PathBuf,
    frames: usize,
    batches: usize,
    pending: Pending,
}

/// What a commit is doing, so that [`DatasetWriter::open`] can undo an interrupted one.
#[derive(Debug, Serialize, Deserialize)]
struct Journal {
    episode_index: usize,
    /// The data file the episode goes to, and whether it existed before (it has a `.prev`).
    data_file: String,
    data_file_existed: bool,
}

const JOURNAL: &str = "commit.json";

/// Writes (or appends to) a dataset, one episode at a time, in bounded memory.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    options: WriterOptions,
    schema: SchemaRef,
    size: Option<(u32, u32)>,
    /// The size of each extra image feature, once known.
    extra_sizes: Vec<Option<(u32, u32)>>,
    episodes: Vec<EpisodeMeta>,
    stats: BTreeMap<String, Accumulator>,
    open: Option<OpenEpisode>,
}

impl DatasetWriter {
    /// A new dataset in `root` (which must not hold one).
    pub fn create(root: &Path, fps: u32, task: &str) -> Result<Self> {
        Self::create_with(root, WriterOptions::new(fps, task))
    }

    pub fn create_with(root: &Path, options: WriterOptions) -> Result<Self> {
        if root.join(INFO_FILE).exists() {
            return Err(bad(&root.join(INFO_FILE), "a dataset already exists here"));
        }
        if root.join("data").exists() {
            return Err(bad(
                &root.join("data"),
                "exists without meta/info.json: not a dataset this writer started",
            ));
        }
        Self::validate(&options)?;
        fs::create_dir_all(root).map_err(io_err(root))?;
        Ok(Self {
            root: root.to_owned(),
            schema: data_schema(&options.extras, &options.extra_images),
            extra_sizes: vec![None; options.extra_images.len()],
            options,
            size: None,
            episodes: Vec::new(),
            stats: BTreeMap::new(),
            open: None,
        })
    }

    fn validate(options: &WriterOptions) -> Result<()> {
        if options.batch_frames == 0 || options.image_stats_every == 0 || options.fps == 0 {
            return Err(ModelError::InvalidInput(
                "batch_frames, image_stats_every and fps must be at least 1".into(),
            ));
        }
        Ok(())
    }

    /// Opens `root` to append episodes, creating the dataset if there is none. An interrupted
    /// commit is rolled back and redone; an episode left staged by a crash is committed with the
    /// phases `relabel` gives for its states (the writer cannot label; the caller's labeller can).
    pub fn open(
        root: &Path,
        options: WriterOptions,
        relabel: &mut dyn FnMut(&[[f32; ACTION_DIM]]) -> Vec<u8>,
    ) -> Result<(Self, Vec<RecoveredEpisode>)> {
        Self::validate(&options)?;
        let staging = root.join(STAGING_DIR);
        let journal_path = staging.join(JOURNAL);
        let journal: Option<Journal> = match fs::read(&journal_path) {
            Ok(bytes) => Some(
                serde_json::from_slice(&bytes).map_err(|e| bad(&journal_path, e.to_string()))?,
            ),
            Err(_) => None,
        };
        if let Some(journal) = &journal {
            let committed = read_info(root).map_or(0, |i| i.total_episodes);
            if committed <= journal.episode_index {
                Self::roll_back(root, journal)?;
            }
            Self::remove_prev_links(root, journal)?;
            fs::remove_file(&journal_path).map_err(io_err(&journal_path))?;
        }
        let mut writer = if root.join(INFO_FILE).exists() {
            Self::reopen(root, options)?
        } else {
            if root.join("data").exists() && !staging.exists() {
                return Err(bad(
                    &root.join("data"),
                    "exists without meta/info.json: not a dataset this writer started",
                ));
            }
            fs::create_dir_all(root).map_err(io_err(root))?;
            Self {
                root: root.to_owned(),
                schema: data_schema(&options.extras, &options.extra_images),
                extra_sizes: vec![None; options.extra_images.len()],
                options,
                size: None,
                episodes: Vec::new(),
                stats: BTreeMap::new(),
                open: None,
            }
        };
        let mut recovered = Vec::new();
        let mut staged: Vec<PathBuf> = fs::read_dir(&staging)
            .map(|dir| {
                dir.flatten()
                    .map(|e| e.path())
                    .filter(|p| {
                        p.is_dir()
                            && p.file_name()
                                .is_some_and(|n| n.to_string_lossy().starts_with("episode-"))
                    })
                    .collect()
            })
            .unwrap_or_default();
        staged.sort();
        for dir in staged {
            let index = dir
                .file_name()
                .and_then(|n| n.to_string_lossy().strip_prefix("episode-")?.parse().ok());
            let batches = staged_batches(&dir)?;
            if index == Some(writer.episodes.len()) && !batches.is_empty() {
                let states = writer.staged_states(&batches)?;
                let phases = relabel(&states);
                let frames = states.len();
                writer.commit(writer.episodes.len(), &dir, &batches, Some(&phases))?;
                recovered.push(RecoveredEpisode {
                    episode_index: writer.episodes.len() - 1,
                    frames,
                });
            } else {
                fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
            }
        }
        Ok((writer, recovered))
    }

    fn reopen(root: &Path, options: WriterOptions) -> Result<Self> {
        let info = read_info(root)?;
        let info_path = root.join(INFO_FILE);
        let schema = data_schema(&options.extras, &options.extra_images);
        for field in schema.fields() {
            if !info.features.contains_key(field.name()) {
                return Err(bad(
                    &info_path,
                    format!(
                        "has no feature {:?}: it records other columns than this writer",
                        field.name()
                    ),
                ));
            }
        }
        for extra in &options.extras {
            let shape = info.features[&extra.name]["shape"][0].as_u64();
            if shape != Some(extra.width() as u64) {
                return Err(bad(
                    &info_path,
                    format!(
                        "feature {:?} has shape {shape:?}, this writer writes {}",
                        extra.name,
                        extra.width()
                    ),
                ));
            }
        }
        let size_of = |name: &str| {
            let shape = &info.features[name]["shape"];
            match (shape[1].as_u64(), shape[0].as_u64()) {
                (Some(w), Some(h)) if w > 0 && h > 0 => Some((w as u32, h as u32)),
                _ => None,
            }
        };
        let size = size_of(LEFT);
        let extra_sizes = options.extra_images.iter().map(|n| size_of(n)).collect();
        // The dataset's image features beyond the eyes must be this writer's.
        let images_here: Vec<&String> = info
            .features
            .iter()
            .filter(|(name, f)| {
                f["dtype"] == "image" && name.as_str() != LEFT && name.as_str() != RIGHT
            })
            .map(|(name, _)| name)
            .collect();
        if images_here.len() != options.extra_images.len() {
            return Err(bad(
                &info_path,
                format!(
                    "has the image features {images_here:?} beside the eyes; this writer writes {:?}",
                    options.extra_images
                ),
            ));
        }
        let episodes = read_episodes(root)?;
        let frames: usize = episodes.iter().map(|e| e.length).sum();
        if episodes.len() != info.total_episodes || frames != info.total_frames {
            return Err(bad(
                &info_path,
                format!(
                    "says {} episodes and {} frames, the episode metadata {} and {frames}",
                    info.total_episodes,
                    info.total_frames,
                    episodes.len()
                ),
            ));
        }
        let stats = read_stats(root)?
            .iter()
            .map(|(k, s)| (k.clone(), Accumulator::from_stats(s)))
            .collect();
        Ok(Self {
            root: root.to_owned(),
            options,
            schema,
            size,
            extra_sizes,
            episodes,
            stats,
            open: None,
        })
    }

    fn roll_back(root: &Path, journal: &Journal) -> Result<()> {
        let data = root.join(&journal.data_file);
        for path in [
            data.clone(),
            root.join(EPISODES_FILE),
            root.join(STATS_FILE),
        ] {
            let prev = prev_path(&path);
            if prev.exists() {
                fs::rename(&prev, &path).map_err(io_err(&path))?;
            }
        }
        if !journal.data_file_existed && data.exists() {
            fs::remove_file(&data).map_err(io_err(&data))?;
        }
        if journal.episode_index == 0 {
            // The first commit: nothing before it to go back to.
            for file in [EPISODES_FILE, STATS_FILE, TASKS_FILE] {
                let _ = fs::remove_file(root.join(file));
            }
        }
        Ok(())
    }

    fn remove_prev_links(root: &Path, journal: &Journal) -> Result<()> {
        for path in [
            root.join(&journal.data_file),
            root.join(EPISODES_FILE),
            root.join(STATS_FILE),
        ] {
            let prev = prev_path(&path);
            if prev.exists() {
                fs::remove_file(&prev).map_err(io_err(&prev))?;
            }
        }
        Ok(())
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Episodes committed so far.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length).sum()
    }

    /// Starts the next episode (its index); the previous one must have ended.
    pub fn begin_episode(&mut self) -> Result<usize> {
        if self.open.is_some() {
            return Err(ModelError::InvalidInput(
                "an episode is already open".into(),
            ));
        }
        let index = self.episodes.len();
        let dir = self
            .root
            .join(STAGING_DIR)
            .join(format!("episode-{index:06}"));
        if dir.exists() {
            fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        }
        fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        self.open = Some(OpenEpisode {
            index,
            dir,
            frames: 0,
            batches: 0,
            pending: Pending::default(),
        });
        Ok(index)
    }

    /// Frames of the open episode so far (staged or pending).
    pub fn open_frames(&self) -> Option<usize> {
        self.open.as_ref().map(|o| o.frames)
    }

    /// Adds a frame to the open episode, encoding its images as PNG.
    pub fn push(&mut self, frame: &FrameRecord) -> Result<()> {
        let encoded = EncodedFrame {
            left: encode_png(&frame.left)?,
            right: encode_png(&frame.right)?,
            size: frame.left.dimensions(),
            action: frame.action,
            state: frame.state,
            phase: frame.phase,
            extras: Vec::new(),
            extra_images: Vec::new(),
        };
        if frame.right.dimensions() != encoded.size {
            return Err(ModelError::InvalidInput(
                "the two eyes differ in size".into(),
            ));
        }
        self.push_encoded(encoded)
    }

    /// Adds a frame whose images are already encoded; a full batch is staged on disk.
    pub fn push_encoded(&mut self, frame: EncodedFrame) -> Result<()> {
        let width: usize = self.options.extras.iter().map(ExtraFeature::width).sum();
        let Some(open) = self.open.as_mut() else {
            return Err(ModelError::InvalidInput("no episode is open".into()));
        };
        let n = open.frames;
        if *self.size.get_or_insert(frame.size) != frame.size {
            return Err(ModelError::InvalidInput(format!(
                "frame {n}: images are {:?}, this dataset's are {:?}",
                frame.size, self.size
            )));
        }
        if frame.extras.len() != width {
            return Err(ModelError::InvalidInput(format!(
                "frame {n}: {} extra values, the features declare {width}",
                frame.extras.len()
            )));
        }
        if frame.extra_images.len() != self.options.extra_images.len() {
            return Err(ModelError::InvalidInput(format!(
                "frame {n}: {} extra images, the features declare {}",
                frame.extra_images.len(),
                self.options.extra_images.len()
            )));
        }
        for ((name, (_, size)), known) in self
            .options
            .extra_images
            .iter()
            .zip(&frame.extra_images)
            .zip(self.extra_sizes.iter_mut())
        {
            if *known.get_or_insert(*size) != *size {
                return Err(ModelError::InvalidInput(format!(
                    "frame {n}: {name} is {size:?}, this dataset's is {known:?}"
                )));
            }
        }
        if frame
            .action
            .iter()
            .chain(&frame.state)
            .any(|v| !v.is_finite())
            || usize::from(frame.phase) >= surgmoe_shared::NUM_PHASES
        {
            return Err(ModelError::InvalidInput(format!(
                "frame {n}: non-finite action/state or phase out of range"
            )));
        }
        let p = &mut open.pending;
        p.left.push(frame.left);
        p.right.push(frame.right);
        p.actions.extend(frame.action);
        p.states.extend(frame.state);
        p.phases.push(i64::from(frame.phase));
        p.extras.extend(frame.extras);
        p.extra_images
            .resize_with(self.options.extra_images.len(), Vec::new);
        for (images, (bytes, _)) in p.extra_images.iter_mut().zip(frame.extra_images) {
            images.push(bytes);
        }
        open.frames += 1;
        if p.phases.len() >= self.options.batch_frames {
            self.stage_pending()?;
        }
        Ok(())
    }

    /// Writes the pending frames of the open episode as one staged batch file.
    fn stage_pending(&mut self) -> Result<()> {
        let first_index = self.total_frames();
        let width: usize = self.options.extras.iter().map(ExtraFeature::width).sum();
        let Some(open) = self.open.as_mut() else {
            return Ok(());
        };
        let p = std::mem::take(&mut open.pending);
        if p.phases.is_empty() {
            return Ok(());
        }
        let rows = p.phases.len();
        let first_frame = open.frames - rows;
        let fps = self.options.fps as f32;
        let mut columns: Vec<ArrayRef> = vec![
            image_struct(&p.left)?,
            image_struct(&p.right)?,
            fixed_list(p.actions, ACTION_DIM)?,
            fixed_list(p.states, ACTION_DIM)?,
            Arc::new(Int64Array::from(p.phases)),
            Arc::new(Float32Array::from_iter_values(
                (first_frame..first_frame + rows).map(|f| f as f32 / fps),
            )),
            Arc::new(Int64Array::from_iter_values(
                (first_frame..first_frame + rows).map(|f| f as i64),
            )),
            Arc::new(Int64Array::from(vec![open.index as i64; rows])),
            Arc::new(Int64Array::from_iter_values(
                (first_index + first_frame..first_index + first_frame + rows).map(|i| i as i64),
            )),
            Arc::new(Int64Array::from(vec![0i64; rows])),
        ];
        let mut offset = 0;
        for extra in &self.options.extras {
            let w = extra.width();
            let values: Vec<f32> = (0..rows)
                .flat_map(|r| {
                    let at = r * width + offset;
                    p.extras[at..at + w].iter().copied()
                })
                .collect();
            columns.push(fixed_list(values, w)?);
            offset += w;
        }
        for i in 0..self.options.extra_images.len() {
            columns.push(image_struct(
                p.extra_images.get(i).map_or(&[][..], Vec::as_slice),
            )?);
        }
        let batch = RecordBatch::try_new(self.schema.clone(), columns)
            .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        let path = open.dir.join(format!("batch-{:06}.parquet", open.batches));
        write_parquet(&path, self.schema.clone(), [Ok(batch)])?;
        open.batches += 1;
        Ok(())
    }

    /// Ends the open episode and commits it; `phases` (one per frame) replace the labels the
    /// frames carried, for a labeller that needs the whole episode. Returns its index.
    pub fn end_episode(&mut self, phases: Option<&[u8]>) -> Result<usize> {
        self.stage_pending()?;
        let Some(open) = self.open.take() else {
            return Err(ModelError::InvalidInput("no episode is open".into()));
        };
        if open.frames == 0 {
            fs::remove_dir_all(&open.dir).map_err(io_err(&open.dir))?;
            return Err(ModelError::InvalidInput(
                "an episode needs at least one frame".into(),
            ));
        }
        if let Some(phases) = phases
            && phases.len() != open.frames
        {
            // Kept staged: the next open() commits it with its own labels.
            return Err(ModelError::InvalidInput(format!(
                "{} phases for {} frames",
                phases.len(),
                open.frames
            )));
        }
        let batches = staged_batches(&open.dir)?;
        self.commit(open.index, &open.dir, &batches, phases)?;
        Ok(open.index)
    }

    /// Ends the open episode with only the frames it already staged, labelled by `relabel`:
    /// a write failed, so the frames not yet staged are dropped, and what reached the disk is
    /// kept. Answers the committed episode, or `None` when nothing was staged. A failed commit
    /// leaves the batches staged (and any half-done commit journalled): the writer must then be
    /// dropped and [`DatasetWriter::open`]ed again, which rolls the commit back and commits the
    /// episode, exactly as after a crash.
    pub fn end_episode_staged(
        &mut self,
        relabel: &mut dyn FnMut(&[[f32; ACTION_DIM]]) -> Vec<u8>,
    ) -> Result<Option<RecoveredEpisode>> {
        let Some(open) = self.open.take() else {
            return Ok(None);
        };
        let batches = staged_batches(&open.dir)?;
        if batches.is_empty() {
            fs::remove_dir_all(&open.dir).map_err(io_err(&open.dir))?;
            return Ok(None);
        }
        let states = self.staged_states(&batches)?;
        let phases = relabel(&states);
        self.commit(open.index, &open.dir, &batches, Some(&phases))?;
        Ok(Some(RecoveredEpisode {
            episode_index: open.index,
            frames: states.len(),
        }))
    }

    /// Drops the open episode and what it staged.
    pub fn discard_episode(&mut self) -> Result<()> {
        if let Some(open) = self.open.take() {
            fs::remove_dir_all(&open.dir).map_err(io_err(&open.dir))?;
        }
        Ok(())
    }

    /// One whole episode (begin, every frame, end).
    pub fn add_episode(&mut self, frames: &[FrameRecord]) -> Result<()> {
        if frames.is_empty() {
            return Err(ModelError::InvalidInput(
                "an episode needs at least one frame".into(),
            ));
        }
        self.begin_episode()?;
        for frame in frames {
            if let Err(e) = self.push(frame) {
                self.discard_episode()?;
                return Err(e);
            }
        }
        self.end_episode(None).map(|_| ())
    }

    /// Checks that the dataset holds an episode; every episode is already on disk.
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.open.is_some() {
            self.end_episode(None)?;
        }
        if self.episodes.is_empty() {
            return Err(ModelError::InvalidInput("no episodes were added".into()));
        }
        Ok(self.root)
    }

    fn staged_states(&self, batches: &[PathBuf]) -> Result<Vec<[f32; ACTION_DIM]>> {
        let mut states = Vec::new();
        for path in batches {
            for batch in batches_of(path, self.options.batch_frames)? {
                let batch = batch?;
                let col = batch
                    .column_by_name(STATE)
                    .ok_or_else(|| bad(path, "no state column"))?;
                states.extend(super::read::vectors(col, STATE, path)?);
            }
        }
        Ok(states)
    }

    /// Appends the staged batches to the data files and rewrites the metadata.
    fn commit(
        &mut self,
        index: usize,
        dir: &Path,
        batches: &[PathBuf],
        phases: Option<&[u8]>,
    ) -> Result<()> {
        // Statistics and length from the staged files (bounded: one batch at a time).
        let mut stats: BTreeMap<String, Accumulator> = BTreeMap::new();
        let mut length = 0usize;
        let mut staged_bytes = 0u64;
        for path in batches {
            staged_bytes += fs::metadata(path).map_err(io_err(path))?.len();
            for batch in batches_of(path, self.options.batch_frames)? {
                let batch = batch?;
                let batch = match phases {
                    Some(p) => with_phases(&batch, &p[length..length + batch.num_rows()])?,
                    None => batch,
                };
                self.add_stats(&mut stats, &batch, length, path)?;
                length += batch.num_rows();
            }
        }
        let from = self.total_frames();
        let (chunk, file, existed) = match self.episodes.last() {
            Some(last) => {
                let path = self.root.join(data_file(last.chunk, last.file));
                let size = fs::metadata(&path).map_err(io_err(&path))?.len();
                if size + staged_bytes > self.options.data_file_bytes {
                    let next = last.chunk * CHUNKS_SIZE + last.file + 1;
                    (next / CHUNKS_SIZE, next % CHUNKS_SIZE, false)
                } else {
                    (last.chunk, last.file, true)
                }
            }
            None => (0, 0, false),
        };
        let target_name = data_file(chunk, file);
        let target = self.root.join(&target_name);
        let journal = Journal {
            episode_index: index,
            data_file: target_name,
            data_file_existed: existed,
        };
        let staging = self.root.join(STAGING_DIR);
        let journal_path = staging.join(JOURNAL);
        write_atomically(
            &journal_path,
            &serde_json::to_vec(&journal).map_err(|e| bad(&journal_path, e.to_string()))?,
        )?;
        for path in [
            &target,
            &self.root.join(EPISODES_FILE),
            &self.root.join(STATS_FILE),
        ] {
            if path.exists() {
                let prev = prev_path(path);
                let _ = fs::remove_file(&prev);
                fs::hard_link(path, &prev).map_err(io_err(&prev))?;
            }
        }

        // The data file: what it held, then the episode.
        let rows = self.options.batch_frames;
        let old: Box<dyn Iterator<Item = Result<RecordBatch>>> = if existed {
            Box::new(batches_of(&target, rows)?)
        } else {
            Box::new(std::iter::empty())
        };
        let mut offset = 0usize;
        let mut new = Vec::new();
        for path in batches {
            new.push(batches_of(path, rows)?);
        }
        let new = new.into_iter().flatten().map(|batch| {
            let batch = batch?;
            let n = batch.num_rows();
            let batch = match phases {
                Some(p) => with_phases(&batch, &p[offset..offset + n])?,
                None => batch,
            };
            offset += n;
            Ok(batch)
        });
        write_parquet(&target, self.schema.clone(), old.chain(new))?;

        self.episodes.push(EpisodeMeta {
            index,
            length,
            from,
            to: from + length,
            chunk,
            file,
        });
        for (name, acc) in stats {
            self.stats.entry(name).or_default().merge(&acc);
        }
        self.write_meta()?;
        // Committed: info.json names the episode. Clean up.
        for path in [
            target,
            self.root.join(EPISODES_FILE),
            self.root.join(STATS_FILE),
        ] {
            let _ = fs::remove_file(prev_path(&path));
        }
        fs::remove_file(&journal_path).map_err(io_err(&journal_path))?;
        fs::remove_dir_all(dir).map_err(io_err(dir))?;
        Ok(())
    }

    fn add_stats(
        &self,
        stats: &mut BTreeMap<String, Accumulator>,
        batch: &RecordBatch,
        first_frame: usize,
        path: &Path,
    ) -> Result<()> {
        let read = super::read::vectors;
        for a in read(column(batch, ACTION, path)?, ACTION, path)? {
            stats
                .entry(ACTION.into())
                .or_default()
                .add(&a.map(f64::from));
        }
        for s in read(column(batch, STATE, path)?, STATE, path)? {
            stats
                .entry(STATE.into())
                .or_default()
                .add(&s.map(f64::from));
        }
        for p in super::read::integers(column(batch, PHASE, path)?, PHASE, path)? {
            stats.entry(PHASE.into()).or_default().add(&[p as f64]);
        }
        for extra in &self.options.extras {
            let values = super::read::float_rows(
                column(batch, &extra.name, path)?,
                &extra.name,
                extra.width(),
                path,
            )?;
            for row in values {
                stats
                    .entry(extra.name.clone())
                    .or_default()
                    .add(&row.iter().map(|v| f64::from(*v)).collect::<Vec<_>>());
            }
        }
        let eyes = [LEFT, RIGHT]
            .into_iter()
            .chain(self.options.extra_images.iter().map(String::as_str));
        for eye in eyes {
            let images = super::read::images(column(batch, eye, path)?, eye, path)?;
            for (i, bytes) in images.iter().enumerate() {
                if !(first_frame + i).is_multiple_of(self.options.image_stats_every) {
                    continue;
                }
                let image = image::load_from_memory(bytes)
                    .map_err(|e| bad(path, format!("{eye} frame {}: {e}", first_frame + i)))?
                    .to_rgb8();
                stats.entry(eye.into()).or_default().add_image(&image);
            }
        }
        Ok(())
    }

    fn write_meta(&self) -> Result<()> {
        let e = self.episodes.len();
        let ints = |f: &dyn Fn(&EpisodeMeta) -> usize| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(
                self.episodes.iter().map(|m| f(m) as i64),
            ))
        };
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for _ in 0..e {
            tasks.values().append_value(&self.options.task);
            tasks.append(true);
        }
        let columns: Vec<(&str, ArrayRef)> = vec![
            ("episode_index", ints(&|m| m.index)),
            ("tasks", Arc::new(tasks.finish())),
            ("length", ints(&|m| m.length)),
            ("data/chunk_index", ints(&|m| m.chunk)),
            ("data/file_index", ints(&|m| m.file)),
            ("dataset_from_index", ints(&|m| m.from)),
            ("dataset_to_index", ints(&|m| m.to)),
            ("meta/episodes/chunk_index", ints(&|_| 0)),
            ("meta/episodes/file_index", ints(&|_| 0)),
        ];
        let schema = Arc::new(Schema::new(
            columns
                .iter()
                .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
                .collect::<Vec<_>>(),
        ));
        let batch = RecordBatch::try_new(
            schema.clone(),
            columns.into_iter().map(|(_, a)| a).collect(),
        )
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        write_parquet(&self.root.join(EPISODES_FILE), schema, [Ok(batch)])?;

        if !self.root.join(TASKS_FILE).exists() {
            self.write_tasks()?;
        }

        let stats: serde_json::Map<String, Value> = self
            .stats
            .iter()
            .map(|(k, acc)| {
                (
                    k.clone(),
                    stats_json(
                        &acc.finish(),
                        k == LEFT || k == RIGHT || self.options.extra_images.contains(k),
                    ),
                )
            })
            .collect();
        let stats_path = self.root.join(STATS_FILE);
        write_atomically(
            &stats_path,
            &serde_json::to_vec_pretty(&Value::Object(stats))
                .map_err(|e| bad(&stats_path, e.to_string()))?,
        )?;

        let (w, h) = self.size.unwrap_or((0, 0));
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        let image =
            json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
        let mut features = json!({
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
        });
        for extra in &self.options.extras {
            features[&extra.name] =
                json!({"dtype": "float32", "shape": [extra.width()], "names": extra.names});
        }
        for (name, size) in self.options.extra_images.iter().zip(&self.extra_sizes) {
            let (w, h) = size.unwrap_or((0, 0));
            features[name] = json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]});
        }
        let info = json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "ur5e",
            "fps": self.options.fps,
            "total_episodes": e,
            "total_frames": self.total_frames(),
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": (self.options.data_file_bytes / (1024 * 1024)).max(1),
            "video_files_size_in_mb": 200,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "splits": {"train": format!("0:{e}")},
            "features": features,
        });
        // info.json last: it is what makes the episode part of the dataset.
        let info_path = self.root.join(INFO_FILE);
        write_atomically(
            &info_path,
            &serde_json::to_vec_pretty(&info).map_err(|e| bad(&info_path, e.to_string()))?,
        )
    }

    fn write_tasks(&self) -> Result<()> {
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
        let schema = Arc::new(
            Schema::new(vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ])
            .with_metadata([("pandas".to_owned(), pandas.to_string())].into()),
        );
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from(vec![0i64])),
                Arc::new(StringArray::from(vec![self.options.task.as_str()])),
            ],
        )
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
        write_parquet(&self.root.join(TASKS_FILE), schema, [Ok(batch)])
    }
}

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| bad(path, format!("no column {name:?}")))
}

/// `batch` with its phase column replaced.
fn with_phases(batch: &RecordBatch, phases: &[u8]) -> Result<RecordBatch> {
    let at = batch
        .schema()
        .index_of(PHASE)
        .map_err(|e| ModelError::InvalidInput(e.to_string()))?;
    let mut columns = batch.columns().to_vec();
    columns[at] = Arc::new(Int64Array::from_iter_values(
        phases.iter().map(|p| i64::from(*p)),
    ));
    RecordBatch::try_new(batch.schema(), columns)
        .map_err(|e| ModelError::InvalidInput(e.to_string()))
}

/// The complete batch files of a staged episode, in order (a `.tmp` a crash left is not one).
fn staged_batches(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut batches: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "parquet"))
        .collect();
    batches.sort();
    for path in &batches {
        // A batch is renamed into place only when complete; check it anyway.
        row_count(path)?;
    }
    let _ = fs::read_dir(dir).map(|d| {
        d.flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "tmp"))
            .for_each(|p| {
                let _ = fs::remove_file(p);
            });
    });
    Ok(batches)
}

#[cfg(test)]
mod tests {
    use super::super::Dataset;
    use super::super::tests::frames;
    use super::*;

    fn no_relabel(states: &[[f32; 4]]) -> Vec<u8> {
        vec![4; states.len()]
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
    fn data_files_split_by_size_and_read_back_across_them() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut options = WriterOptions::new(30, "t");
        options.batch_frames = 4;
        // Small enough that every episode after the first starts a new file.
        options.data_file_bytes = 2_000;
        let mut writer = DatasetWriter::create_with(&root, options).unwrap();
        for e in 0..3 {
            writer.add_episode(&frames(e, 9)).unwrap();
        }
        writer.finish().unwrap();
        for f in 0..3 {
            assert!(root.join(data_file(0, f)).exists(), "file {f}");
        }
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.len(), 27);
        assert_eq!(ds.meta[2].file, 2);
        for (t, want) in frames(2, 9).iter().enumerate() {
            let (l, r) = ds.images(18 + t).unwrap();
            assert_eq!((&l, &r), (&want.left, &want.right), "frame {t}");
        }
        // A large limit appends episodes to the same file.
        let root = dir.path().join("one");
        let mut writer = DatasetWriter::create(&root, 30, "t").unwrap();
        writer.add_episode(&frames(0, 9)).unwrap();
        writer.add_episode(&frames(1, 9)).unwrap();
        let ds = Dataset::open(&root).unwrap();
        assert_eq!((ds.meta[1].chunk, ds.meta[1].file), (0, 0));
        assert_eq!(ds.images(10).unwrap().0, frames(1, 9)[1].left);
    }

    #[test]
    fn a_crash_mid_episode_loses_at_most_the_unstaged_frames() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec");
        let mut options = WriterOptions::new(30, "t");
        options.batch_frames = 4;
        let (mut writer, recovered) =
            DatasetWriter::open(&root, options.clone(), &mut no_relabel).unwrap();
        assert!(recovered.is_empty());
        writer.add_episode(&frames(0, 6)).unwrap();
        writer.begin_episode().unwrap();
        for frame in &frames(1, 10) {
            writer.push(frame).unwrap();
        }
        // The process dies here: 8 frames staged in two batches, 2 pending in memory.
        std::mem::forget(writer);
        let before = Dataset::open(&root).unwrap();
        assert_eq!(
            before.episodes.len(),
            1,
            "the committed dataset still reads"
        );
        let (writer, recovered) = DatasetWriter::open(&root, options, &mut no_relabel).unwrap();
        assert_eq!(
            recovered,
            vec![RecoveredEpisode {
                episode_index: 1,
                frames: 8
            }]
        );
        assert_eq!(writer.episodes(), 2);
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.episodes, vec![(0, 6), (6, 14)]);
        assert_eq!(ds.phases[6..], [4; 8], "relabelled by the caller");
        assert_eq!(ds.images(13).unwrap().1, frames(1, 10)[7].right);
        assert!(!root.join(STAGING_DIR).join("episode-000001").exists());
    }

    #[test]
    fn an_episode_cut_short_by_a_failed_write_keeps_what_it_staged() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec");
        let mut options = WriterOptions::new(30, "t");
        options.batch_frames = 4;
        let (mut writer, _) = DatasetWriter::open(&root, options, &mut no_relabel).unwrap();
        writer.add_episode(&frames(0, 6)).unwrap();
        writer.begin_episode().unwrap();
        for frame in &frames(1, 10) {
            writer.push(frame).unwrap();
        }
        // 8 frames staged in two batches, 2 pending: the caller saw a write fail and ends it.
        let kept = writer.end_episode_staged(&mut no_relabel).unwrap();
        assert_eq!(
            kept,
            Some(RecoveredEpisode {
                episode_index: 1,
                frames: 8
            })
        );
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.episodes, vec![(0, 6), (6, 14)]);
        assert_eq!(ds.images(13).unwrap().1, frames(1, 10)[7].right);
        assert_eq!(ds.phases[6..], [4; 8], "labelled by the caller");
        assert!(!root.join(STAGING_DIR).join("episode-000001").exists());
        // Nothing staged: nothing committed, nothing left behind.
        writer.begin_episode().unwrap();
        writer.push(&frames(2, 1)[0]).unwrap();
        assert_eq!(writer.end_episode_staged(&mut no_relabel).unwrap(), None);
        assert_eq!(writer.episodes(), 2);
        assert!(!root.join(STAGING_DIR).join("episode-000002").exists());
    }

    #[test]
    fn an_interrupted_commit_is_rolled_back_and_redone() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec");
        let options = WriterOptions::new(30, "t");
        let (mut writer, _) = DatasetWriter::open(&root, options.clone(), &mut no_relabel).unwrap();
        writer.add_episode(&frames(0, 5)).unwrap();
        let info_before = fs::read(root.join(INFO_FILE)).unwrap();
        let episodes_before = fs::read(root.join(EPISODES_FILE)).unwrap();
        writer.add_episode(&frames(1, 3)).unwrap();
        // Replay a crash between the data file's rename and info.json: the second episode's
        // rows are in the data file, the metadata still describes one episode.
        let data = root.join(data_file(0, 0));
        let staged = root.join(STAGING_DIR).join("episode-000001");
        fs::create_dir_all(&staged).unwrap();
        // The staged batch: the committed episode's rows, as a staged file holds them.
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.len(), 8);
        let rows: Vec<RecordBatch> = batches_of(&data, 100)
            .unwrap()
            .map(|b| b.unwrap())
            .collect();
        let (first, second) = match rows.as_slice() {
            [all] => (all.slice(0, 5), all.slice(5, 3)),
            [a, b] => (a.clone(), b.clone()),
            other => panic!("{} batches", other.len()),
        };
        write_parquet(
            &staged.join("batch-000000.parquet"),
            second.schema(),
            [Ok(second)],
        )
        .unwrap();
        fs::hard_link(&data, prev_path(&data)).unwrap();
        // .prev of the data file must be the one-episode file: rebuild it.
        fs::remove_file(prev_path(&data)).unwrap();
        write_parquet(&prev_path(&data), first.schema(), [Ok(first)]).unwrap();
        write_atomically(&root.join(INFO_FILE), &info_before).unwrap();
        write_atomically(&root.join(EPISODES_FILE), &episodes_before).unwrap();
        let journal = Journal {
            episode_index: 1,
            data_file: data_file(0, 0),
            data_file_existed: true,
        };
        write_atomically(
            &root.join(STAGING_DIR).join(JOURNAL),
            &serde_json::to_vec(&journal).unwrap(),
        )
        .unwrap();
        let (writer, recovered) = DatasetWriter::open(&root, options, &mut no_relabel).unwrap();
        assert_eq!(recovered.len(), 1);
        assert_eq!(writer.episodes(), 2);
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(ds.episodes, vec![(0, 5), (5, 8)]);
        assert_eq!(ds.images(6).unwrap().0, frames(1, 3)[1].left);
        assert!(!prev_path(&data).exists());
    }

    #[test]
    fn appending_refuses_a_dataset_with_other_columns() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        DatasetWriter::create(&root, 30, "t")
            .unwrap()
            .add_episode(&frames(0, 3))
            .unwrap();
        let mut options = WriterOptions::new(30, "t");
        options.extras = vec![ExtraFeature::new("policy.gripper", ["p".to_owned()])];
        let err = DatasetWriter::open(&root, options, &mut no_relabel)
            .unwrap_err()
            .to_string();
        assert!(err.contains("policy.gripper"), "{err}");
    }

    #[test]
    fn extras_are_written_and_read() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut options = WriterOptions::new(30, "t");
        options.extras = vec![
            ExtraFeature::new("policy.phase_probs", (0..5).map(|i| format!("p{i}"))),
            ExtraFeature::new("policy.gripper", ["p".to_owned()]),
        ];
        let mut writer = DatasetWriter::create_with(&root, options).unwrap();
        writer.begin_episode().unwrap();
        for (t, f) in frames(0, 4).into_iter().enumerate() {
            writer
                .push_encoded(EncodedFrame {
                    left: encode_png(&f.left).unwrap(),
                    right: encode_png(&f.right).unwrap(),
                    size: (8, 6),
                    action: f.action,
                    state: f.state,
                    phase: f.phase,
                    extras: vec![0.1, 0.2, 0.3, 0.2, 0.2, t as f32 / 4.0],
                    extra_images: Vec::new(),
                })
                .unwrap();
        }
        assert!(
            writer
                .push_encoded(EncodedFrame {
                    left: vec![],
                    right: vec![],
                    size: (8, 6),
                    action: [0.0; 4],
                    state: [0.0; 4],
                    phase: 0,
                    extras: vec![1.0],
                    extra_images: Vec::new(),
                })
                .is_err(),
            "the wrong number of extras"
        );
        writer.end_episode(None).unwrap();
        let ds = Dataset::open(&root).unwrap();
        let gripper = ds.extra(0, "policy.gripper").unwrap().unwrap();
        assert_eq!(gripper, vec![vec![0.0], vec![0.25], vec![0.5], vec![0.75]]);
        assert_eq!(
            ds.extra(0, "policy.phase_probs").unwrap().unwrap()[3].len(),
            5
        );
        assert!(ds.extra(0, "nothing").unwrap().is_none());
        assert_eq!(ds.stats["policy.gripper"].count, 4);
    }

    #[test]
    fn extra_images_are_written_at_their_own_size_and_a_writer_without_them_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let display = "observation.images.display_left".to_owned();
        let mut options = WriterOptions::new(30, "t");
        options.extra_images = vec![display.clone()];
        let big = |t: u8| {
            encode_png(&RgbImage::from_fn(16, 12, |x, y| {
                image::Rgb([t, (x * 9) as u8, (y * 20) as u8])
            }))
            .unwrap()
        };
        let mut writer = DatasetWriter::create_with(&root, options.clone()).unwrap();
        writer.begin_episode().unwrap();
        let mut pushed = Vec::new();
        for (t, f) in frames(0, 4).into_iter().enumerate() {
            let image = big(t as u8 * 40);
            pushed.push(image.clone());
            writer
                .push_encoded(EncodedFrame {
                    left: encode_png(&f.left).unwrap(),
                    right: encode_png(&f.right).unwrap(),
                    size: (8, 6),
                    action: f.action,
                    state: f.state,
                    phase: f.phase,
                    extras: Vec::new(),
                    extra_images: vec![(image, (16, 12))],
                })
                .unwrap();
        }
        let frame = |extra_images| EncodedFrame {
            left: vec![],
            right: vec![],
            size: (8, 6),
            action: [0.0; 4],
            state: [0.0; 4],
            phase: 0,
            extras: Vec::new(),
            extra_images,
        };
        let missing = writer.push_encoded(frame(Vec::new())).unwrap_err();
        assert!(missing.to_string().contains("extra images"), "{missing}");
        let resized = writer
            .push_encoded(frame(vec![(big(0), (8, 6))]))
            .unwrap_err();
        assert!(resized.to_string().contains(&display), "{resized}");
        writer.end_episode(None).unwrap();

        let info: Value = serde_json::from_slice(&fs::read(root.join(INFO_FILE)).unwrap()).unwrap();
        assert_eq!(info["features"][&display]["dtype"], "image");
        assert_eq!(info["features"][&display]["shape"], json!([12, 16, 3]));
        assert_eq!(info["features"][LEFT]["shape"], json!([6, 8, 3]));
        let ds = Dataset::open(&root).unwrap();
        assert_eq!(
            ds.stats[&display].mean.len(),
            3,
            "image statistics per channel"
        );
        let data = root.join(data_file(0, 0));
        let stored: Vec<Vec<u8>> = batches_of(&data, 100)
            .unwrap()
            .flat_map(|b| {
                let b = b.unwrap();
                super::super::read::images(b.column_by_name(&display).unwrap(), &display, &data)
                    .unwrap()
            })
            .collect();
        assert_eq!(stored, pushed, "the images are kept byte for byte");

        // The same options append; a writer that does not write the display view is refused.
        DatasetWriter::open(&root, options, &mut no_relabel).unwrap();
        let err = DatasetWriter::open(&root, WriterOptions::new(30, "t"), &mut no_relabel)
            .unwrap_err()
            .to_string();
        assert!(err.contains(&display), "{err}");
    }
}
