//! Gallery snapshots on disk: written atomically (temp file, fsync, rename, fsync of the
//! directory), read back whole or refused.
//!
//! The file is one `proto` message (`Message::Snapshot`) so it carries the wire version: a file
//! of another version, a truncated or corrupt one, or another robot's, is refused with a clear
//! error and the daemon does not start (starting empty would overwrite the file at the next
//! write, losing what was stored).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use swarm_reid_proto::{self as wire, Message};

#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a gallery snapshot of this build: {source}")]
    Decode { path: PathBuf, source: wire::DecodeError },
    #[error("{path}: holds a {kind} message, not a snapshot")]
    NotASnapshot { path: PathBuf, kind: &'static str },
    #[error("{path}: the snapshot of robot {found}, this daemon is robot {want}")]
    WrongRobot { path: PathBuf, found: u32, want: u32 },
}

/// The snapshot file of `robot` in `dir` (the name is part of the contract, in `proto`).
pub fn path_of(dir: &Path, robot: u32) -> PathBuf {
    wire::contract::snapshot_path(dir, robot)
}

/// Write `bytes` to `path` so that a crash at any point leaves either the old file or the new
/// one, never a mix.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), PersistError> {
    begin(path, |mut w| {
        w.write_all(bytes)?;
        Ok(w)
    })?
    .commit()
}

/// A snapshot file being written: the bytes go to a temporary file now (into the page cache,
/// cheap), the durable part ([`Pending::commit`]: fsync, rename, fsync of the directory) runs
/// later, off the owner loop. No buffer of the snapshot's size is ever held.
#[derive(Debug)]
pub struct Pending {
    path: PathBuf,
    tmp: PathBuf,
    file: File,
}

/// Start writing `path` with `write`, which streams the content into the file.
pub fn begin(
    path: &Path,
    write: impl FnOnce(std::io::BufWriter<File>) -> std::io::Result<std::io::BufWriter<File>>,
) -> Result<Pending, PersistError> {
    let io = |source| PersistError::Io { path: path.to_path_buf(), source };
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(io)?;
    let tmp = path.with_extension("snapshot.tmp");
    let file = File::create(&tmp).map_err(io)?;
    let w = write(std::io::BufWriter::with_capacity(1 << 16, file)).map_err(io)?;
    let file = w.into_inner().map_err(|e| io(e.into_error()))?;
    Ok(Pending { path: path.to_path_buf(), tmp, file })
}

impl Pending {
    /// Make it durable and visible: after this the file is the new snapshot; a crash before
    /// it leaves the old one.
    pub fn commit(self) -> Result<(), PersistError> {
        let io = |source| PersistError::Io { path: self.path.clone(), source };
        self.file.sync_all().map_err(io)?;
        drop(self.file);
        std::fs::rename(&self.tmp, &self.path).map_err(io)?;
        let dir = self.path.parent().unwrap_or(Path::new("."));
        File::open(dir).and_then(|d| d.sync_all()).map_err(io)?;
        Ok(())
    }
}

/// Read the snapshot of `robot`; `Ok(None)` when there is none yet.
pub fn load(dir: &Path, robot: u32) -> Result<Option<wire::Snapshot>, PersistError> {
    let path = path_of(dir, robot);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(PersistError::Io { path, source }),
    };
    // A snapshot of an older wire version whose snapshot is the same is read too.
    match wire::decode_snapshot(&bytes) {
        Err(source) => Err(PersistError::Decode { path, source }),
        Ok(Message::Snapshot(s)) if s.robot != robot => {
            Err(PersistError::WrongRobot { path, found: s.robot, want: robot })
        }
        Ok(Message::Snapshot(s)) => Ok(Some(s)),
        Ok(other) => Err(PersistError::NotASnapshot { path, kind: other.kind() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn snapshot(robot: u32) -> wire::Snapshot {
        wire::Snapshot {
            robot,
            dim: 4,
            step: 3,
            now_us: 600_000,
            classes: vec![],
            pending: vec![],
            next_counter: 2,
            aliases: vec![],
            masses: vec![],
            seen: vec![],
        }
    }

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("swarm-reid-persist-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// What the daemon writes (borrowed from the gallery) reads back as the gallery's state.
    #[test]
    fn the_borrowed_snapshot_reads_back_as_the_exported_state() {
        use swarm_reid_core::synth::SplitMix64;
        use swarm_reid_core::*;
        let cfg = GalleryConfig { min_class_size: 3, min_classes: 2, cluster_every: 5, ..GalleryConfig::default() };
        let mut g = SwarmReidGallery::new(RobotId(4), 8, cfg, ExchangeConfig::default());
        let mut rng = SplitMix64::new(3);
        for i in 0..40u64 {
            let axis = (i % 3) as usize;
            let v: Vec<f32> = (0..8).map(|j| if j == axis { 1.0 } else { 0.02 * rng.normal() as f32 }).collect();
            let meta = SampleMeta {
                id: ObservationId(i),
                origin: RobotId(4),
                joints_visible: 17,
                observed_at: SimTime(i),
                track: None,
            };
            g.observe(SimTime(i), Observation { embedding: v, meta });
        }
        assert!(g.class_count() >= 2);
        let views = g.class_views();
        let bytes = wire::encode_snapshot(&swarm_reid_proto::convert::engine_snapshot_ref(&g, &views, 7, SimTime(40)));
        let Ok(Message::Snapshot(s)) = wire::decode(&bytes) else { panic!("not a snapshot") };
        assert_eq!((s.step, s.now_us), (7, 40));
        assert_eq!(swarm_reid_proto::convert::state_from_wire(s), g.export());
    }

    /// The baseline's file too: its absorbed mass, the fused sizes of its aliases and its seen
    /// set come back, and the restored gallery exports the same state.
    #[test]
    fn a_baseline_snapshot_reads_back_and_resumes() {
        use swarm_reid_core::*;
        let (bc, x) =
            (BaselineConfig { memory_per_cluster: 2, ..BaselineConfig::default() }, ExchangeConfig::default());
        let mut a = BaselineGallery::new(RobotId(1), 4, bc.clone(), x.clone());
        let mut b = BaselineGallery::new(RobotId(4), 4, bc.clone(), x.clone());
        for i in 0..6u64 {
            for (g, origin) in [(&mut a, 1), (&mut b, 4)] {
                let axis = (i % 2) as usize + usize::from(origin == 1);
                let mut v = vec![0.01 * i as f32; 4];
                v[axis] = 1.0;
                let meta = SampleMeta {
                    id: ObservationId(i),
                    origin: RobotId(origin),
                    joints_visible: 17,
                    observed_at: SimTime(i),
                    track: None,
                };
                g.observe(SimTime(i), Observation { embedding: v, meta });
            }
        }
        b.merge(SimTime(6), &a.offer(SimTime(6), &OfferRequest::all(true, false)));
        let state = b.export();
        assert!(!state.masses.is_empty() && !state.aliases.is_empty() && !state.seen.is_empty());
        let views = b.class_views();
        let bytes = wire::encode_snapshot(&swarm_reid_proto::convert::engine_snapshot_ref(&b, &views, 2, SimTime(6)));
        let Ok(Message::Snapshot(s)) = wire::decode(&bytes) else { panic!("not a snapshot") };
        let read = swarm_reid_proto::convert::state_from_wire(s);
        assert_eq!(read, state);
        let mut back = BaselineGallery::new(RobotId(4), 4, bc, x);
        back.restore(SimTime(6), &read).unwrap();
        assert_eq!(back.export(), state);
    }

    #[test]
    fn round_trip_and_refusals() {
        let dir = tmpdir("rt");
        assert!(load(&dir, 1).unwrap().is_none());
        let path = path_of(&dir, 1);
        write_atomic(&path, &wire::encode(&Message::Snapshot(snapshot(1)))).unwrap();
        assert_eq!(load(&dir, 1).unwrap(), Some(snapshot(1)));
        assert!(!path.with_extension("snapshot.tmp").exists());
        // Another robot's file under this robot's name.
        write_atomic(&path, &wire::encode(&Message::Snapshot(snapshot(2)))).unwrap();
        assert!(matches!(load(&dir, 1), Err(PersistError::WrongRobot { found: 2, .. })));
        // A truncated file, and one of another wire version.
        let good = wire::encode(&Message::Snapshot(snapshot(1)));
        std::fs::write(&path, &good[..good.len() - 2]).unwrap();
        let err = load(&dir, 1).unwrap_err();
        assert!(err.to_string().contains("not a gallery snapshot"), "{err}");
        let mut other = good.clone();
        other[0] = other[0].wrapping_add(1);
        std::fs::write(&path, &other).unwrap();
        assert!(matches!(
            load(&dir, 1),
            Err(PersistError::Decode { source: wire::DecodeError::WrongVersion { .. }, .. })
        ));
        // Written by a build of an older version whose snapshot is the same: read; older still,
        // refused. (Versions below 128 are one byte.)
        let mut older = good.clone();
        older[0] = wire::SNAPSHOT_SINCE as u8;
        std::fs::write(&path, &older).unwrap();
        assert_eq!(load(&dir, 1).unwrap(), Some(snapshot(1)));
        older[0] = wire::SNAPSHOT_SINCE as u8 - 1;
        std::fs::write(&path, &older).unwrap();
        assert!(matches!(
            load(&dir, 1),
            Err(PersistError::Decode { source: wire::DecodeError::WrongVersion { .. }, .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
