//! Recorded feature streams for `swarm-sim replay`: a folder of NumPy `.npy` files, or a seeded
//! synthetic stream generated in memory (`--demo`).
//!
//! | file | dtype, shape | |
//! |---|---|---|
//! | `gallery_features.npy` | float32 `[N, D]` | arrival order |
//! | `gallery_ids.npy` | int64 `[N]` | true identity, scoring only |
//! | `gallery_joints.npy` | uint8 `[N]` | optional, default 17 |
//! | `gallery_cams.npy` | int64 `[N]` | optional (torchreid's same-camera filter) |
//! | `gallery_tracks.npy` | int64 `[N]` | optional, tracker ids for the baseline |
//! | `query_features.npy` | float32 `[Q, D]` | |
//! | `query_ids.npy` | int64 `[Q]` | |
//! | `query_cams.npy` | int64 `[Q]` | optional |
//!
//! Every problem is one line naming the file and what was expected.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use swarm_reid_core::synth::{self, SynthConfig};

/// A stream ready to replay.
#[derive(Clone, Debug, PartialEq)]
pub struct Stream {
    pub dim: usize,
    pub features: Vec<f32>,
    pub ids: Vec<i64>,
    pub joints: Vec<u8>,
    pub cams: Option<Vec<i64>>,
    pub tracks: Option<Vec<i64>>,
    pub query_features: Vec<f32>,
    pub query_ids: Vec<i64>,
    pub query_cams: Option<Vec<i64>>,
}

impl Stream {
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.features[i * self.dim..(i + 1) * self.dim]
    }
}

/// Why a stream folder could not be read.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error("{path}: missing (expected {expected})")]
    Missing { path: PathBuf, expected: &'static str },
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid .npy file: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: dtype {got}, expected {expected}")]
    DType { path: PathBuf, got: String, expected: &'static str },
    #[error("{path}: shape {got:?}, expected {expected}")]
    Shape { path: PathBuf, got: Vec<u64>, expected: String },
}

struct Array<T> {
    shape: Vec<u64>,
    data: Vec<T>,
}

fn read<T: npyz::Deserialize>(
    dir: &Path,
    name: &str,
    dtypes: &[&str],
    expected: &'static str,
) -> Result<Option<Array<T>>, StreamError> {
    let path = dir.join(name);
    let file = match File::open(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(StreamError::Io { path, source }),
    };
    let corrupt =
        |path: &Path, e: &dyn std::fmt::Display| StreamError::Corrupt { path: path.to_owned(), reason: e.to_string() };
    let npy = npyz::NpyFile::new(BufReader::new(file)).map_err(|e| corrupt(&path, &e))?;
    let descr = match npy.dtype() {
        npyz::DType::Plain(ts) => ts.to_string(),
        other => format!("{other:?}"),
    };
    if !dtypes.contains(&descr.as_str()) {
        return Err(StreamError::DType { path, got: descr, expected });
    }
    if npy.order() != npyz::Order::C {
        return Err(corrupt(&path, &"Fortran order; expected C order (numpy's default)"));
    }
    let shape = npy.shape().to_vec();
    let len: u64 = shape.iter().product();
    let data = npy.into_vec::<T>().map_err(|e| corrupt(&path, &e))?;
    if data.len() as u64 != len {
        return Err(corrupt(&path, &format!("holds {} values, its header promises {len}", data.len())));
    }
    Ok(Some(Array { shape, data }))
}

fn required<T>(a: Option<Array<T>>, dir: &Path, name: &str, expected: &'static str) -> Result<Array<T>, StreamError> {
    a.ok_or_else(|| StreamError::Missing { path: dir.join(name), expected })
}

fn check_1d<T>(a: &Array<T>, dir: &Path, name: &str, n: usize, what: &str) -> Result<(), StreamError> {
    if a.shape.len() != 1 || a.shape[0] != n as u64 {
        return Err(StreamError::Shape {
            path: dir.join(name),
            got: a.shape.clone(),
            expected: format!("[{n}] ({what})"),
        });
    }
    Ok(())
}

fn features(dir: &Path, name: &str) -> Result<Array<f32>, StreamError> {
    const E: &str = "float32 [N, D]";
    let a = required(read::<f32>(dir, name, &["<f4"], E)?, dir, name, E)?;
    if a.shape.len() != 2 || a.shape[1] == 0 {
        return Err(StreamError::Shape { path: dir.join(name), got: a.shape, expected: "[N, D] with D > 0".into() });
    }
    Ok(a)
}

const I64: &[&str] = &["<i8"];

fn ids_for(dir: &Path, name: &str, n: usize, what: &str, optional: bool) -> Result<Option<Vec<i64>>, StreamError> {
    const E: &str = "int64 [N]";
    let a = read::<i64>(dir, name, I64, E)?;
    let a = if optional {
        match a {
            Some(a) => a,
            None => return Ok(None),
        }
    } else {
        required(a, dir, name, E)?
    };
    check_1d(&a, dir, name, n, what)?;
    Ok(Some(a.data))
}

/// Load a stream folder.
pub fn load(dir: &Path) -> Result<Stream, StreamError> {
    if !dir.is_dir() {
        return Err(StreamError::Missing { path: dir.to_owned(), expected: "a folder of .npy files" });
    }
    let g = features(dir, "gallery_features.npy")?;
    let (n, dim) = (g.shape[0] as usize, g.shape[1] as usize);
    let ids = ids_for(dir, "gallery_ids.npy", n, "one per gallery_features row", false)?.unwrap_or_default();
    let joints = match read::<u8>(dir, "gallery_joints.npy", &["|u1", "<u1"], "uint8 [N]")? {
        Some(a) => {
            check_1d(&a, dir, "gallery_joints.npy", n, "one per gallery_features row")?;
            a.data
        }
        None => vec![17; n],
    };
    let cams = ids_for(dir, "gallery_cams.npy", n, "one per gallery_features row", true)?;
    let tracks = ids_for(dir, "gallery_tracks.npy", n, "one per gallery_features row", true)?;
    let q = features(dir, "query_features.npy")?;
    if q.shape[1] as usize != dim {
        return Err(StreamError::Shape {
            path: dir.join("query_features.npy"),
            got: q.shape,
            expected: format!("[Q, {dim}] (the dimension of gallery_features.npy)"),
        });
    }
    let nq = q.shape[0] as usize;
    let query_ids = ids_for(dir, "query_ids.npy", nq, "one per query_features row", false)?.unwrap_or_default();
    let query_cams = ids_for(dir, "query_cams.npy", nq, "one per query_features row", true)?;
    Ok(Stream { dim, features: g.data, ids, joints, cams, tracks, query_features: q.data, query_ids, query_cams })
}

/// The `--demo` stream: seeded, in memory, no files needed.
pub fn demo(seed: u64, samples: usize) -> Stream {
    demo_with(&SynthConfig { seed, samples, ..demo_config() })
}

/// The `--demo` stream's shape: 30 people whose identity vectors share a common component
/// (cosine 0.4 between any two), in look-alike triples (cosine ~0.94 within a triple), three
/// viewpoints each and noisy samples (cosine ~0.9 between two samples of one view), so the
/// gallery has work to do. It is not a model of any real embedder: its noise is isotropic, so
/// nearest-sample retrieval stays easy once a person has a class.
pub fn demo_config() -> SynthConfig {
    SynthConfig { common: 0.4, lookalike: 0.9, group: 3, noise: 0.3, view_spread: 0.5, ..SynthConfig::default() }
}

pub fn demo_with(cfg: &SynthConfig) -> Stream {
    let s = synth::generate(cfg);
    Stream {
        dim: s.dim,
        features: s.features,
        ids: s.ids,
        joints: s.joints,
        cams: None,
        tracks: None,
        query_features: s.query_features,
        query_ids: s.query_ids,
        query_cams: None,
    }
}

/// Write a stream folder (used by tests and by anyone converting their own features).
pub fn save(dir: &Path, s: &Stream) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let n = s.len() as u64;
    let d = s.dim as u64;
    write_npy(&dir.join("gallery_features.npy"), &[n, d], &s.features)?;
    write_npy(&dir.join("gallery_ids.npy"), &[n], &s.ids)?;
    write_npy(&dir.join("gallery_joints.npy"), &[n], &s.joints)?;
    if let Some(c) = &s.cams {
        write_npy(&dir.join("gallery_cams.npy"), &[n], c)?;
    }
    if let Some(t) = &s.tracks {
        write_npy(&dir.join("gallery_tracks.npy"), &[n], t)?;
    }
    let q = s.query_ids.len() as u64;
    write_npy(&dir.join("query_features.npy"), &[q, d], &s.query_features)?;
    write_npy(&dir.join("query_ids.npy"), &[q], &s.query_ids)?;
    if let Some(c) = &s.query_cams {
        write_npy(&dir.join("query_cams.npy"), &[q], c)?;
    }
    Ok(())
}

/// Write one C-order `.npy` array, atomically (temp file, then rename).
pub fn write_npy<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[u64],
    data: &[T],
) -> std::io::Result<()> {
    use npyz::WriterBuilder;
    let tmp = path.with_extension("npy.tmp");
    {
        let file = std::io::BufWriter::new(File::create(&tmp)?);
        let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(file).begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()?;
    }
    std::fs::rename(&tmp, path)
}
