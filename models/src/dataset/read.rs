//! The reader: per-frame numbers in memory, images (and extra columns) read one row group at a
//! time from whichever data file holds them, with a cache of recently read row groups bounded in
//! bytes.

use std::collections::VecDeque;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use image::RgbImage;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ParquetRecordBatchReaderBuilder};

use super::{
    ACTION, ACTION_DIM, DatasetInfo, FeatureStats, LEFT, PHASE, RIGHT, STATE, bad, read_info,
    read_stats,
};
use crate::error::{ModelError, Result};

/// One episode as `meta/episodes` describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeMeta {
    pub index: usize,
    pub length: usize,
    /// Global frame indices [from, to).
    pub from: usize,
    pub to: usize,
    /// The data file that holds it.
    pub chunk: usize,
    pub file: usize,
}

pub(super) fn open_metadata(path: &Path) -> Result<(File, ArrowReaderMetadata)> {
    let file = File::open(path).map_err(|e| ModelError::io(path, e))?;
    let metadata = ArrowReaderMetadata::load(&file, Default::default())
        .map_err(|e| bad(path, format!("not a readable parquet file: {e}")))?;
    Ok((file, metadata))
}

/// Rows in a parquet file, from its footer.
pub(super) fn row_count(path: &Path) -> Result<usize> {
    let (_, metadata) = open_metadata(path)?;
    Ok(metadata.metadata().file_metadata().num_rows() as usize)
}

/// Reads the given row groups (all when `None`) and the named columns (all when empty).
fn read_groups(
    path: &Path,
    groups: Option<Vec<usize>>,
    columns: &[&str],
) -> Result<Vec<RecordBatch>> {
    let (file, metadata) = open_metadata(path)?;
    let mut builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, metadata.clone());
    if !columns.is_empty() {
        let roots = columns
            .iter()
            .filter_map(|c| metadata.schema().index_of(c).ok())
            .collect::<Vec<_>>();
        builder = builder.with_projection(ProjectionMask::roots(metadata.parquet_schema(), roots));
    }
    if let Some(groups) = groups {
        builder = builder.with_row_groups(groups);
    }
    let reader = builder.build().map_err(|e| bad(path, e.to_string()))?;
    reader
        .map(|b| b.map_err(|e| bad(path, format!("corrupt parquet data: {e}"))))
        .collect()
}

pub(super) fn integers(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<i64>> {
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

/// A list column of `width` floats per row.
pub(super) fn float_rows(
    array: &ArrayRef,
    name: &str,
    width: usize,
    path: &Path,
) -> Result<Vec<Vec<f32>>> {
    if width == 1
        && !matches!(
            array.data_type(),
            arrow_schema::DataType::FixedSizeList(..) | arrow_schema::DataType::List(..)
        )
    {
        return Ok(floats(array, name, path)?
            .into_iter()
            .map(|v| vec![v])
            .collect());
    }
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
    if widths.iter().any(|w| *w != width) {
        return Err(bad(
            path,
            format!("column {name:?} must hold {width} values per frame"),
        ));
    }
    let flat = floats(&values, name, path)?;
    Ok(flat
        .chunks_exact(width.max(1))
        .map(<[f32]>::to_vec)
        .collect())
}

pub(super) fn vectors(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<[f32; ACTION_DIM]>> {
    let rows = float_rows(array, name, ACTION_DIM, path)?;
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad(
            path,
            format!("column {name:?} holds non-finite values"),
        ));
    }
    Ok(rows.iter().map(|c| [c[0], c[1], c[2], c[3]]).collect())
}

pub(super) fn images(array: &ArrayRef, name: &str, path: &Path) -> Result<Vec<Vec<u8>>> {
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

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| bad(path, format!("no column {name:?}")))
}

/// Every `meta/episodes/chunk-*/file-*.parquet`, in episode order.
pub(super) fn read_episodes(root: &Path) -> Result<Vec<EpisodeMeta>> {
    let files = parquet_files(&root.join("meta/episodes"));
    if files.is_empty() {
        return Err(bad(
            &root.join(super::EPISODES_FILE),
            "missing (every v3.0 dataset has episode metadata)",
        ));
    }
    let mut episodes = Vec::new();
    for path in &files {
        for b in read_groups(path, None, &[])? {
            let get = |name: &str| -> Result<Vec<i64>> {
                match b.column_by_name(name) {
                    Some(col) => integers(col, name, path),
                    None => Ok(vec![0; b.num_rows()]),
                }
            };
            let index = integers(column(&b, "episode_index", path)?, "episode_index", path)?;
            let length = integers(column(&b, "length", path)?, "length", path)?;
            let (from, to) = (get("dataset_from_index")?, get("dataset_to_index")?);
            let (chunk, file) = (get("data/chunk_index")?, get("data/file_index")?);
            for i in 0..b.num_rows() {
                let u = |v: i64| usize::try_from(v).map_err(|_| bad(path, "negative index"));
                episodes.push(EpisodeMeta {
                    index: u(index[i])?,
                    length: u(length[i])?,
                    from: u(from[i])?,
                    to: u(to[i])?,
                    chunk: u(chunk[i])?,
                    file: u(file[i])?,
                });
            }
        }
    }
    episodes.sort_by_key(|e| e.index);
    Ok(episodes)
}

/// `dir/*/*.parquet`, sorted.
fn parquet_files(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    if let Ok(chunks) = std::fs::read_dir(dir) {
        for chunk in chunks.flatten() {
            if let Ok(entries) = std::fs::read_dir(chunk.path()) {
                files.extend(
                    entries
                        .flatten()
                        .map(|f| f.path())
                        .filter(|p| p.extension().is_some_and(|e| e == "parquet")),
                );
            }
        }
    }
    files.sort();
    files
}

#[derive(Debug)]
struct DataFile {
    path: PathBuf,
    /// First row of each row group.
    group_starts: Vec<usize>,
}

impl DataFile {
    fn group_of(&self, row: usize) -> (usize, usize) {
        let g = self.group_starts.partition_point(|&s| s <= row) - 1;
        (g, row - self.group_starts[g])
    }
}

type Images = Arc<Vec<(Vec<u8>, Vec<u8>)>>;
/// (data file, row group).
type GroupKey = (usize, usize);

/// Bytes of decoded row groups a dataset keeps (least recently used out first). Sized so that
/// training's random access over the paper's 120 + 50 episodes at 128 × 96 (2.6 GB of images)
/// reads each row group once; a dataset written before row groups were split holds all its
/// images in one group, which must then stay cached rather than be read again for every frame
/// of another group.
pub const IMAGE_CACHE_BYTES: usize = 4 << 30;

/// Row groups of images, least recently used first, their stored bytes within a budget (the
/// group read last is kept even when it alone is over it).
#[derive(Debug)]
struct ImageCache {
    budget: usize,
    bytes: usize,
    groups: VecDeque<(GroupKey, Images, usize)>,
}

impl ImageCache {
    fn new(budget: usize) -> Self {
        Self {
            budget,
            bytes: 0,
            groups: VecDeque::new(),
        }
    }

    /// The group, now the most recently used.
    fn get(&mut self, key: GroupKey) -> Option<Images> {
        let at = self.groups.iter().position(|(k, _, _)| *k == key)?;
        let entry = self.groups.remove(at)?;
        let images = entry.1.clone();
        self.groups.push_back(entry);
        Some(images)
    }

    fn insert(&mut self, key: GroupKey, images: Images) {
        let size = images.iter().map(|(l, r)| l.len() + r.len()).sum::<usize>();
        self.bytes += size;
        self.groups.push_back((key, images, size));
        while self.bytes > self.budget && self.groups.len() > 1 {
            if let Some((_, _, evicted)) = self.groups.pop_front() {
                self.bytes -= evicted;
            }
        }
    }
}

/// A dataset: per-frame columns in memory, images read on demand.
#[derive(Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    /// (first frame, one past the last frame) per episode, in episode order.
    pub episodes: Vec<(usize, usize)>,
    /// `meta/episodes` for each of them.
    pub meta: Vec<EpisodeMeta>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub states: Vec<[f32; ACTION_DIM]>,
    pub phases: Vec<u8>,
    pub episode_of: Vec<usize>,
    pub stats: BTreeMap<String, FeatureStats>,
    files: Vec<DataFile>,
    /// (data file, row in it) per frame.
    location: Vec<(u32, u32)>,
    cache: Mutex<ImageCache>,
}

use std::collections::BTreeMap;

/// One frame while opening: (episode, frame, action, state, phase, file, row).
type Row = (i64, i64, [f32; 4], [f32; 4], u8, u32, u32);

impl Dataset {
    pub fn open(root: &Path) -> Result<Self> {
        let info = read_info(root)?;
        let info_path = root.join(super::INFO_FILE);
        for feature in [LEFT, RIGHT, ACTION, PHASE] {
            if !info.features.contains_key(feature) {
                return Err(bad(&info_path, format!("feature {feature:?} is missing")));
            }
        }
        let data_dir = root.join("data");
        let data_files = parquet_files(&data_dir);
        if data_files.is_empty() {
            return Err(bad(&data_dir, "no data/chunk-*/file-*.parquet files"));
        }
        let mut rows: Vec<Row> = Vec::new();
        let mut files = Vec::new();
        for (f, path) in data_files.iter().enumerate() {
            let (_, metadata) = open_metadata(path)?;
            let mut group_starts = Vec::new();
            let mut start = 0usize;
            for g in metadata.metadata().row_groups() {
                group_starts.push(start);
                start += g.num_rows() as usize;
            }
            let mut row = 0u32;
            let scalars = [
                "index",
                "episode_index",
                "frame_index",
                PHASE,
                ACTION,
                STATE,
            ];
            for b in read_groups(path, None, &scalars)? {
                let episode = integers(column(&b, "episode_index", path)?, "episode_index", path)?;
                let frame = integers(column(&b, "frame_index", path)?, "frame_index", path)?;
                let phase = integers(column(&b, PHASE, path)?, PHASE, path)?;
                let action = vectors(column(&b, ACTION, path)?, ACTION, path)?;
                let state = match b.column_by_name(STATE) {
                    Some(col) => vectors(col, STATE, path)?,
                    None => vec![[0.0; 4]; b.num_rows()],
                };
                for i in 0..b.num_rows() {
                    let p = u8::try_from(phase[i])
                        .ok()
                        .filter(|p| usize::from(*p) < surgmoe_shared::NUM_PHASES)
                        .ok_or_else(|| {
                            bad(path, format!("row {i}: phase {} is not 0..4", phase[i]))
                        })?;
                    rows.push((episode[i], frame[i], action[i], state[i], p, f as u32, row));
                    row += 1;
                }
            }
            files.push(DataFile {
                path: path.clone(),
                group_starts,
            });
        }
        rows.sort_by_key(|r| (r.0, r.1));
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
            if i == 0 || row.0 != rows[i - 1].0 {
                episodes.push((i, i + 1));
            } else if let Some(last) = episodes.last_mut() {
                last.1 = i + 1;
            }
            episode_of.push(episodes.len() - 1);
        }
        let meta = read_episodes(root)?;
        if meta.len() != episodes.len() || info.total_episodes != episodes.len() {
            return Err(bad(
                &root.join(super::EPISODES_FILE),
                format!(
                    "{} episodes listed, info.json says {}, the data holds {}",
                    meta.len(),
                    info.total_episodes,
                    episodes.len()
                ),
            ));
        }
        let stats = read_stats(root)?;
        let mut dataset = Self {
            root: root.to_owned(),
            info,
            episodes,
            meta,
            actions: Vec::with_capacity(rows.len()),
            states: Vec::with_capacity(rows.len()),
            phases: Vec::with_capacity(rows.len()),
            episode_of,
            stats,
            files,
            location: Vec::with_capacity(rows.len()),
            cache: Mutex::new(ImageCache::new(IMAGE_CACHE_BYTES)),
        };
        for (_, _, a, s, p, f, r) in rows {
            dataset.actions.push(a);
            dataset.states.push(s);
            dataset.phases.push(p);
            dataset.location.push((f, r));
        }
        Ok(dataset)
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

    /// Several datasets as one, for training on their union (the paper's random-viewpoint model
    /// on the 120 fixed + 50 random-viewpoint sets): episodes, frames and files follow each other
    /// in the order given. They must share the frame rate, the image size and the features.
    /// `root` and `meta` paths stay the first dataset's and its statistics are pooled; reading
    /// frames, images and extras works across all of them.
    pub fn concat(parts: Vec<Dataset>) -> Result<Dataset> {
        let mut parts = parts.into_iter();
        let Some(mut all) = parts.next() else {
            return Err(ModelError::InvalidInput("no dataset to combine".into()));
        };
        for part in parts {
            let differs = |what: &str, a: String, b: String| {
                ModelError::InvalidInput(format!(
                    "{} and {} differ in {what} ({a} vs {b}); they cannot be trained on together",
                    all.root.display(),
                    part.root.display()
                ))
            };
            if part.info.fps != all.info.fps {
                return Err(differs(
                    "frame rate",
                    all.info.fps.to_string(),
                    part.info.fps.to_string(),
                ));
            }
            if part.image_size() != all.image_size() {
                return Err(differs(
                    "image size",
                    format!("{:?}", all.image_size()),
                    format!("{:?}", part.image_size()),
                ));
            }
            let keys = |d: &Dataset| {
                d.info
                    .features
                    .keys()
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            if part.info.features.keys().ne(all.info.features.keys()) {
                return Err(differs("features", keys(&all), keys(&part)));
            }
            let frames = all.phases.len();
            let episodes = all.episodes.len();
            let files = u32::try_from(all.files.len())
                .map_err(|_| ModelError::InvalidInput("too many data files".into()))?;
            all.episodes
                .extend(part.episodes.iter().map(|(a, b)| (a + frames, b + frames)));
            all.meta.extend(part.meta.iter().map(|m| EpisodeMeta {
                index: m.index + episodes,
                from: m.from + frames,
                to: m.to + frames,
                ..*m
            }));
            all.actions.extend(&part.actions);
            all.states.extend(&part.states);
            all.phases.extend(&part.phases);
            all.episode_of
                .extend(part.episode_of.iter().map(|e| e + episodes));
            all.location
                .extend(part.location.iter().map(|(f, row)| (f + files, *row)));
            for (name, stats) in &part.stats {
                let pooled = match all.stats.get(name) {
                    Some(mine) => pool_stats(mine, stats),
                    None => stats.clone(),
                };
                all.stats.insert(name.clone(), pooled);
            }
            all.files.extend(part.files);
            all.info.total_episodes += part.info.total_episodes;
            all.info.total_frames += part.info.total_frames;
        }
        Ok(all)
    }

    /// Frame `i`'s two images as stored (PNG or JPEG bytes).
    pub fn image_bytes(&self, i: usize) -> Result<(Vec<u8>, Vec<u8>)> {
        let &(f, row) = self.location.get(i).ok_or_else(|| {
            ModelError::InvalidInput(format!("frame {i} is not in the dataset ({})", self.len()))
        })?;
        let file = &self.files[f as usize];
        let (group, offset) = file.group_of(row as usize);
        let key = (f as usize, group);
        let cached = self
            .cache
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .get(key);
        let images = match cached {
            Some(images) => images,
            None => {
                let mut pairs = Vec::new();
                for b in read_groups(&file.path, Some(vec![group]), &[LEFT, RIGHT])? {
                    let left = images(column(&b, LEFT, &file.path)?, LEFT, &file.path)?;
                    let right = images(column(&b, RIGHT, &file.path)?, RIGHT, &file.path)?;
                    pairs.extend(left.into_iter().zip(right));
                }
                let images = Arc::new(pairs);
                self.cache
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .insert(key, images.clone());
                images
            }
        };
        images
            .get(offset)
            .cloned()
            .ok_or_else(|| bad(&file.path, format!("row {row} is missing")))
    }

    /// Frame `i`'s image of another image feature (a recording's display view), as stored;
    /// `None` when the dataset has no such feature. Read from its row group, uncached.
    pub fn extra_image_bytes(&self, i: usize, name: &str) -> Result<Option<Vec<u8>>> {
        if self
            .info
            .features
            .get(name)
            .is_none_or(|f| f["dtype"] != "image")
        {
            return Ok(None);
        }
        let &(f, row) = self.location.get(i).ok_or_else(|| {
            ModelError::InvalidInput(format!("frame {i} is not in the dataset ({})", self.len()))
        })?;
        let file = &self.files[f as usize];
        let (group, offset) = file.group_of(row as usize);
        let mut stored = Vec::new();
        for b in read_groups(&file.path, Some(vec![group]), &[name])? {
            stored.extend(images(column(&b, name, &file.path)?, name, &file.path)?);
        }
        stored
            .into_iter()
            .nth(offset)
            .map(Some)
            .ok_or_else(|| bad(&file.path, format!("row {row} is missing")))
    }

    /// Decodes frame `i`'s stereo pair.
    pub fn images(&self, i: usize) -> Result<(RgbImage, RgbImage)> {
        let (left, right) = self.image_bytes(i)?;
        let path = self
            .location
            .get(i)
            .map(|(f, _)| self.files[*f as usize].path.clone())
            .unwrap_or_default();
        let decode = |bytes: &[u8], eye: &str| -> Result<RgbImage> {
            image::load_from_memory(bytes)
                .map(|img| img.to_rgb8())
                .map_err(|e| bad(&path, format!("frame {i} {eye}: {e}")))
        };
        Ok((decode(&left, "left")?, decode(&right, "right")?))
    }

    /// Image size (height, width) declared in info.json.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        let shape = self.info.features.get(LEFT)?.get("shape")?.as_array()?;
        Some((
            shape.first()?.as_u64()? as usize,
            shape.get(1)?.as_u64()? as usize,
        ))
    }

    /// An extra float-vector feature's rows for one episode, or `None` when the dataset has no
    /// such feature.
    pub fn extra(&self, episode: usize, name: &str) -> Result<Option<Vec<Vec<f32>>>> {
        let Some(feature) = self.info.features.get(name) else {
            return Ok(None);
        };
        let width = feature["shape"][0].as_u64().unwrap_or(1) as usize;
        let &(from, to) = self.episodes.get(episode).ok_or_else(|| {
            ModelError::InvalidInput(format!("episode {episode} is not in the dataset"))
        })?;
        let mut out = Vec::with_capacity(to - from);
        let mut loaded: Option<(GroupKey, Vec<Vec<f32>>)> = None;
        for i in from..to {
            let (f, row) = self.location[i];
            let file = &self.files[f as usize];
            let (group, offset) = file.group_of(row as usize);
            let key = (f as usize, group);
            if loaded.as_ref().is_none_or(|(k, _)| *k != key) {
                let mut rows = Vec::new();
                for b in read_groups(&file.path, Some(vec![group]), &[name])? {
                    rows.extend(float_rows(
                        column(&b, name, &file.path)?,
                        name,
                        width,
                        &file.path,
                    )?);
                }
                loaded = Some((key, rows));
            }
            let rows = &loaded
                .as_ref()
                .map(|(_, r)| r)
                .ok_or_else(|| bad(&file.path, "unread"))?;
            out.push(
                rows.get(offset)
                    .cloned()
                    .ok_or_else(|| bad(&file.path, format!("row {row} is missing")))?,
            );
        }
        Ok(Some(out))
    }

    /// The data file holding frame `i` (for messages and downloads).
    pub fn file_of(&self, i: usize) -> Option<&Path> {
        let (f, _) = *self.location.get(i)?;
        Some(&self.files[f as usize].path)
    }

    /// Writes one episode's rows, every column, as a parquet file to `out` (one row group in
    /// memory at a time).
    pub fn write_episode<W: std::io::Write + Send>(&self, episode: usize, out: W) -> Result<W> {
        let &(from, to) = self.episodes.get(episode).ok_or_else(|| {
            ModelError::InvalidInput(format!("episode {episode} is not in the dataset"))
        })?;
        // Runs of consecutive rows in one file, in frame order.
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for &(f, row) in &self.location[from..to] {
            let (f, row) = (f as usize, row as usize);
            match runs.last_mut() {
                Some((rf, _, end)) if *rf == f && *end == row => *end += 1,
                _ => runs.push((f, row, row + 1)),
            }
        }
        let mut writer: Option<parquet::arrow::ArrowWriter<W>> = None;
        let mut out = Some(out);
        for (f, start, end) in runs {
            let file = &self.files[f];
            let (first, _) = file.group_of(start);
            let (last, _) = file.group_of(end - 1);
            for g in first..=last {
                let group_start = file.group_starts[g];
                let mut at = group_start;
                for batch in read_groups(&file.path, Some(vec![g]), &[])? {
                    let (lo, hi) = (start.max(at), end.min(at + batch.num_rows()));
                    if lo < hi {
                        let slice = batch.slice(lo - at, hi - lo);
                        if writer.is_none() {
                            let props = parquet::file::properties::WriterProperties::builder()
                                .set_compression(parquet::basic::Compression::SNAPPY)
                                .build();
                            let target = out.take().ok_or_else(|| bad(&file.path, "no output"))?;
                            writer = Some(
                                parquet::arrow::ArrowWriter::try_new(
                                    target,
                                    slice.schema(),
                                    Some(props),
                                )
                                .map_err(|e| bad(&file.path, e.to_string()))?,
                            );
                        }
                        if let Some(w) = writer.as_mut() {
                            w.write(&slice)
                                .map_err(|e| bad(&file.path, e.to_string()))?;
                            w.flush().map_err(|e| bad(&file.path, e.to_string()))?;
                        }
                    }
                    at += batch.num_rows();
                }
            }
        }
        let writer =
            writer.ok_or_else(|| bad(&self.root, format!("episode {episode} is empty")))?;
        writer
            .into_inner()
            .map_err(|e| bad(&self.root, e.to_string()))
    }
}

/// The statistics of two sets of samples together (count-weighted mean, pooled variance).
fn pool_stats(a: &FeatureStats, b: &FeatureStats) -> FeatureStats {
    let (na, nb) = (a.count as f64, b.count as f64);
    let n = (na + nb).max(1.0);
    let mut out = FeatureStats {
        count: a.count + b.count,
        ..FeatureStats::default()
    };
    for i in 0..a.mean.len().min(b.mean.len()) {
        let mean = (a.mean[i] * na + b.mean[i] * nb) / n;
        let second = |s: &FeatureStats, j: usize| {
            s.std.get(j).map_or(0.0, |d| d * d) + s.mean[j] * s.mean[j]
        };
        let var = ((second(a, i) * na + second(b, i) * nb) / n - mean * mean).max(0.0);
        out.mean.push(mean);
        out.std.push(var.sqrt());
        out.min.push(
            a.min
                .get(i)
                .copied()
                .unwrap_or(f64::INFINITY)
                .min(b.min.get(i).copied().unwrap_or(f64::INFINITY)),
        );
        out.max.push(
            a.max
                .get(i)
                .copied()
                .unwrap_or(f64::NEG_INFINITY)
                .max(b.max.get(i).copied().unwrap_or(f64::NEG_INFINITY)),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::tests::frames;
    use super::super::{DatasetWriter, EPISODES_FILE, INFO_FILE, data_file};
    use super::*;

    fn group(frames: usize, bytes: usize) -> Images {
        Arc::new(vec![(vec![0; bytes / 2], vec![0; bytes / 2]); frames])
    }

    #[test]
    fn the_image_cache_keeps_what_is_used_within_its_budget() {
        let mut cache = ImageCache::new(1000);
        cache.insert((0, 0), group(1, 600));
        cache.insert((0, 1), group(1, 300));
        // A hit makes the group the most recently used, so the next one evicts the other.
        assert!(cache.get((0, 0)).is_some());
        cache.insert((0, 2), group(1, 300));
        assert!(cache.get((0, 1)).is_none());
        assert!(cache.get((0, 0)).is_some() && cache.get((0, 2)).is_some());
        assert_eq!(cache.bytes, 900);
        // A group over the whole budget is kept alone: the frame asked for is in it.
        cache.insert((1, 0), group(2, 1000));
        assert_eq!(cache.groups.len(), 1);
        assert_eq!(cache.bytes, 2000);
        assert!(cache.get((1, 0)).is_some());
        cache.insert((1, 1), group(1, 10));
        assert!(cache.get((1, 0)).is_none());
        assert_eq!(cache.bytes, 10);
    }

    #[test]
    fn broken_directories_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut writer = DatasetWriter::create(&root, 30, "t").unwrap();
        writer.add_episode(&frames(0, 4)).unwrap();
        writer.finish().unwrap();
        let data = root.join(data_file(0, 0));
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

    #[test]
    fn one_episode_is_written_on_its_own() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut options = super::super::WriterOptions::new(30, "t");
        options.batch_frames = 3;
        let mut writer = DatasetWriter::create_with(&root, options).unwrap();
        writer.add_episode(&frames(0, 4)).unwrap();
        writer.add_episode(&frames(1, 7)).unwrap();
        let ds = Dataset::open(&root).unwrap();
        let bytes = ds.write_episode(1, Vec::new()).unwrap();
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(bytes))
            .unwrap()
            .build()
            .unwrap();
        let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
        let rows: usize = batches.iter().map(RecordBatch::num_rows).sum();
        assert_eq!(rows, 7);
        let episode = integers(
            batches[0].column_by_name("episode_index").unwrap(),
            "e",
            &root,
        );
        assert_eq!(episode.unwrap()[0], 1);
        assert!(ds.write_episode(2, Vec::new()).is_err());
    }

    #[test]
    fn a_frame_past_the_end_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ds");
        let mut writer = DatasetWriter::create(&root, 30, "t").unwrap();
        writer.add_episode(&frames(0, 4)).unwrap();
        let ds = Dataset::open(&root).unwrap();
        assert!(ds.images(4).is_err());
        assert!(ds.extra(1, "phase").is_err());
    }

    #[test]
    fn pooled_statistics_are_those_of_all_the_samples() {
        // {1, 3} and {5}: mean 3, variance (4 + 0 + 4) / 3.
        let a = FeatureStats {
            mean: vec![2.0],
            std: vec![1.0],
            min: vec![1.0],
            max: vec![3.0],
            count: 2,
        };
        let b = FeatureStats {
            mean: vec![5.0],
            std: vec![0.0],
            min: vec![5.0],
            max: vec![5.0],
            count: 1,
        };
        let p = pool_stats(&a, &b);
        assert_eq!(p.count, 3);
        assert!((p.mean[0] - 3.0).abs() < 1e-12);
        assert!((p.std[0] - (8.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!((p.min[0], p.max[0]), (1.0, 5.0));
    }
}
