//! A harvest segment: the records of one file, as columns, written as an `.npz` archive of
//! uncompressed `.npy` members that numpy and the offline tools (`gmmdet score --input`,
//! `Detections::load`) read:
//!
//! | key | dtype | shape | what |
//! |---|---|---|---|
//! | `logits` | `<f4` | (n, D) | the detector's logits |
//! | `labels` | `<u4` | (n,) | its predicted class |
//! | `scores` | `<f4` | (n,) | its confidence |
//! | `boxes` | `<f4` | (n, 4) | x1, y1, x2, y2 |
//! | `detector_id`, `frame_id`, `capture_ns`, `model_id` | `<u8` | (n,) | where it came from |
//! | `max_log_likelihood` | `<f4` | (n,) | the verdict (NaN when not scored) |
//! | `best_class`, `flags` | `<u4` | (n,) | the verdict (docs/schema.md's flags) |
//!
//! Rotation keeps the directory's segments under a byte cap, deleting the oldest first. It
//! deletes only files of the segments' own naming (any scorer's; never a user's file beside
//! them, a relabelled copy say), and on a full disk only when that makes the room a segment
//! needs; a segment that still does not fit is written in halves, down to one record.

use std::io::{Cursor, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use zip::write::FileOptions;
use zip::{CompressionMethod, ZipWriter};

use super::ring::Record;
use gmmdet_core::output::{OutputError, OutputFile};

/// One segment's records, column by column.
#[derive(Debug)]
pub struct Segment {
    dim: usize,
    logits: Vec<f32>,
    labels: Vec<u32>,
    scores: Vec<f32>,
    boxes: Vec<f32>,
    detector_id: Vec<u64>,
    frame_id: Vec<u64>,
    capture_ns: Vec<u64>,
    model_id: Vec<u64>,
    max_ll: Vec<f32>,
    best_class: Vec<u32>,
    flags: Vec<u32>,
}

impl Segment {
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            logits: vec![],
            labels: vec![],
            scores: vec![],
            boxes: vec![],
            detector_id: vec![],
            frame_id: vec![],
            capture_ns: vec![],
            model_id: vec![],
            max_ll: vec![],
            best_class: vec![],
            flags: vec![],
        }
    }

    pub fn push(&mut self, r: &Record) {
        self.logits.extend_from_slice(&r.logits);
        self.labels.push(r.label);
        self.scores.push(r.score);
        self.boxes.extend_from_slice(&r.bbox);
        self.detector_id.push(r.detector_id);
        self.frame_id.push(r.frame_id);
        self.capture_ns.push(r.capture_ns);
        self.model_id.push(r.model_id);
        self.max_ll.push(r.verdict.max_log_likelihood);
        self.best_class.push(r.verdict.best_class);
        self.flags.push(r.verdict.flags);
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Bytes of the members' data (the archive adds a few hundred).
    pub fn bytes(&self) -> u64 {
        (self.len() * (4 * (self.dim + 4 + 5) + 8 * 4)) as u64
    }

    pub fn clear(&mut self) {
        *self = Self::new(self.dim);
    }

    /// The records in `r`, as a segment of their own.
    pub fn part(&self, r: Range<usize>) -> Segment {
        let rows = |v: &[f32], w: usize| v[r.start * w..r.end * w].to_vec();
        Segment {
            dim: self.dim,
            logits: rows(&self.logits, self.dim),
            labels: self.labels[r.clone()].to_vec(),
            scores: self.scores[r.clone()].to_vec(),
            boxes: rows(&self.boxes, 4),
            detector_id: self.detector_id[r.clone()].to_vec(),
            frame_id: self.frame_id[r.clone()].to_vec(),
            capture_ns: self.capture_ns[r.clone()].to_vec(),
            model_id: self.model_id[r.clone()].to_vec(),
            max_ll: self.max_ll[r.clone()].to_vec(),
            best_class: self.best_class[r.clone()].to_vec(),
            flags: self.flags[r].to_vec(),
        }
    }

    /// The `.npz` archive's bytes.
    pub fn to_npz(&self) -> std::io::Result<Vec<u8>> {
        let n = self.len();
        let mut zip = ZipWriter::new(Cursor::new(Vec::new()));
        let opts = FileOptions::default().compression_method(CompressionMethod::Stored);
        let mut member = |key: &str, descr: &str, shape: &[usize], data: Vec<u8>| {
            zip.start_file(format!("{key}.npy"), opts)?;
            zip.write_all(&npy_header(descr, shape))?;
            zip.write_all(&data)
        };
        member("logits", "<f4", &[n, self.dim], le_f32(&self.logits))?;
        member("labels", "<u4", &[n], le_u32(&self.labels))?;
        member("scores", "<f4", &[n], le_f32(&self.scores))?;
        member("boxes", "<f4", &[n, 4], le_f32(&self.boxes))?;
        member("detector_id", "<u8", &[n], le_u64(&self.detector_id))?;
        member("frame_id", "<u8", &[n], le_u64(&self.frame_id))?;
        member("capture_ns", "<u8", &[n], le_u64(&self.capture_ns))?;
        member("model_id", "<u8", &[n], le_u64(&self.model_id))?;
        member("max_log_likelihood", "<f4", &[n], le_f32(&self.max_ll))?;
        member("best_class", "<u4", &[n], le_u32(&self.best_class))?;
        member("flags", "<u4", &[n], le_u32(&self.flags))?;
        Ok(zip.finish()?.into_inner())
    }
}

fn le_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn le_u32(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn le_u64(v: &[u64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// An npy 1.0 header: magic, version, length, and the dict padded so data starts 64-aligned.
fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let unpadded = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    dict.push('\n');
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    h.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h
}

/// The directory's segments, named so that name order is age order, kept under a byte cap.
#[derive(Debug)]
pub struct Rotation {
    dir: PathBuf,
    max_bytes: u64,
    /// Start of this scorer's names: its start time (unix ms, zero-padded) and pid.
    stem: String,
    next: u64,
}

/// What writing one segment did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Written {
    /// Records written, in `files` files.
    pub records: u64,
    pub files: u64,
    /// Older segments deleted (to stay under the cap, or to make room on a full disk).
    pub deleted: u64,
    /// Records that could not be written.
    pub lost: u64,
    /// Why the last lost record was lost.
    pub error: Option<String>,
    /// The files written, which room is never made from.
    pub paths: Vec<PathBuf>,
}

impl Rotation {
    pub fn new(dir: &Path, max_bytes: u64) -> Self {
        let ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis());
        Self {
            dir: dir.to_owned(),
            max_bytes,
            stem: format!("harvest-{ms:013}-{}", std::process::id()),
            next: 0,
        }
    }

    /// Writes the segment as the next file (temporary file, then rename), in parts when the
    /// disk cannot hold it whole, then deletes the oldest segments while all of them exceed
    /// the cap (never the one just written).
    pub fn write(&mut self, seg: &Segment) -> Written {
        // A directory removed while serving is made again.
        let _ = std::fs::create_dir_all(&self.dir);
        let mut w = Written::default();
        self.write_fitting(seg, &mut w);
        w
    }

    /// Bytes the directory can take: the file system's free space and this directory's
    /// segments (which rotation may delete).
    pub fn room(&self) -> u64 {
        free_bytes(&self.dir).saturating_add(segments(&self.dir).iter().map(|(_, n)| n).sum())
    }

    fn write_fitting(&mut self, seg: &Segment, w: &mut Written) {
        let n = seg.len() as u64;
        let bytes = match seg.to_npz() {
            Ok(b) => b,
            Err(e) => return lose(w, n, e.to_string()),
        };
        // Twelve digits: name order stays age order for a segment every millisecond for 30 years.
        let path = self
            .dir
            .join(format!("{}-{:012}.npz", self.stem, self.next));
        loop {
            match OutputFile::check(&path, &[]).and_then(|out| out.write_bytes(&bytes)) {
                Ok(()) => {
                    self.next += 1;
                    w.records += n;
                    w.files += 1;
                    w.deleted += self.enforce_cap(&path);
                    w.paths.push(path);
                    return;
                }
                Err(e) if too_big(&e) => {
                    if disk_full(&e)
                        && self.deleting_makes_room(bytes.len() as u64, &w.paths)
                        && self.delete_oldest(&w.paths)
                    {
                        w.deleted += 1;
                        continue;
                    }
                    // Halves, unless the disk has not even a small file's room: then each half
                    // would only fail again (a core burnt on a full disk).
                    let hopeless = disk_full(&e) && free_bytes(&self.dir) < MIN_FILE_ROOM;
                    if seg.len() > 1 && !hopeless {
                        let half = seg.len() / 2;
                        self.write_fitting(&seg.part(0..half), w);
                        self.write_fitting(&seg.part(half..seg.len()), w);
                    } else {
                        lose(w, n, e.to_string());
                    }
                    return;
                }
                Err(e) => return lose(w, n, e.to_string()),
            }
        }
    }

    /// Whether the file's bytes fit in the free space and the older segments that could be
    /// deleted (not those of this close, `keep`), with a page of slack for each of the file and
    /// its temporary.
    fn deleting_makes_room(&self, bytes: u64, keep: &[PathBuf]) -> bool {
        const SLACK: u64 = 2 * 4096;
        let older: u64 = segments(&self.dir)
            .iter()
            .filter(|(p, _)| !keep.contains(p))
            .map(|(_, n)| n)
            .sum();
        free_bytes(&self.dir).saturating_add(older) >= bytes.saturating_add(SLACK)
    }

    /// Deletes the oldest segment not in `keep`; false when there is none.
    fn delete_oldest(&self, keep: &[PathBuf]) -> bool {
        let mut files = segments(&self.dir);
        files.sort();
        files
            .iter()
            .find(|(p, _)| !keep.contains(p))
            .is_some_and(|(p, _)| std::fs::remove_file(p).is_ok())
    }

    fn enforce_cap(&self, newest: &Path) -> u64 {
        let mut files = segments(&self.dir);
        let mut total: u64 = files.iter().map(|(_, len)| len).sum();
        let mut deleted = 0;
        files.sort();
        for (path, len) in files {
            if total <= self.max_bytes {
                break;
            }
            if path == newest {
                continue;
            }
            if std::fs::remove_file(&path).is_ok() {
                total -= len;
                deleted += 1;
            }
        }
        deleted
    }
}

fn lose(w: &mut Written, n: u64, error: String) {
    w.lost += n;
    w.error = Some(error);
}

/// Free bytes for an unprivileged writer on `dir`'s file system (0 when unknown).
fn free_bytes(dir: &Path) -> u64 {
    rustix::fs::statvfs(dir).map_or(0, |s| s.f_bavail.saturating_mul(s.f_frsize))
}

/// Room a one-record segment needs at least (its archive and the file system's blocks).
const MIN_FILE_ROOM: u64 = 16 << 10;

fn os_error(e: &OutputError) -> Option<i32> {
    match e {
        OutputError::Io { source, .. } => source.raw_os_error(),
        _ => None,
    }
}

/// A full disk or quota: deleting older segments can make room.
fn disk_full(e: &OutputError) -> bool {
    matches!(os_error(e), Some(libc::ENOSPC) | Some(libc::EDQUOT))
}

/// The file did not fit: a full disk, or the file-size limit (EFBIG, where deleting does not
/// help but a smaller file does).
fn too_big(e: &OutputError) -> bool {
    disk_full(e) || os_error(e) == Some(libc::EFBIG)
}

/// The process's file-size limit (RLIMIT_FSIZE), when it has one.
pub fn file_size_limit() -> Option<u64> {
    rustix::process::getrlimit(rustix::process::Resource::Fsize).current
}

/// Whether `name` is a segment's as [`Rotation`] names them:
/// `harvest-<13 digits>-<pid>-<12 digits>.npz`. Nothing else in the directory is rotation's to
/// delete.
pub fn is_segment_name(name: &str) -> bool {
    let digits = |s: &str, n: Option<usize>| {
        !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) && n.is_none_or(|n| s.len() == n)
    };
    let Some(rest) = name
        .strip_prefix("harvest-")
        .and_then(|r| r.strip_suffix(".npz"))
    else {
        return false;
    };
    let parts: Vec<&str> = rest.split('-').collect();
    matches!(parts.as_slice(), [ms, pid, n]
        if digits(ms, Some(13)) && digits(pid, None) && digits(n, Some(12)))
}

/// Removes the temporary files of segments whose scorer is dead (killed while writing): only
/// `.gmmdet-<random>-<segment name>` as the atomic writer names them, never another file; a
/// live scorer's are left alone.
pub fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.map_while(Result::ok) {
        let name = e.file_name().to_string_lossy().to_string();
        let Some(pid) = temporary_of_segment(&name) else {
            continue;
        };
        let dead = rustix::process::Pid::from_raw(pid).is_some_and(|pid| {
            rustix::process::test_kill_process(pid) == Err(rustix::io::Errno::SRCH)
        });
        if dead {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// The writer's pid when `name` is a segment's temporary file (`.gmmdet-<random>-<segment>`).
fn temporary_of_segment(name: &str) -> Option<i32> {
    let (random, segment) = name.strip_prefix(".gmmdet-")?.split_once('-')?;
    if random.is_empty() || !random.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return None;
    }
    if !is_segment_name(segment) {
        return None;
    }
    segment.split('-').nth(2)?.parse().ok()
}

/// Every finished segment in `dir` (any scorer's, by [`is_segment_name`]) with its size.
pub fn segments(dir: &Path) -> Vec<(PathBuf, u64)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return vec![];
    };
    entries
        .map_while(Result::ok)
        .filter(|e| e.file_name().to_str().is_some_and(is_segment_name))
        .filter_map(|e| Some((e.path(), e.metadata().ok()?.len())))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use gmmdet_core::verdict::Verdict;
    use gmmdet_toolkit::data::Detections;

    fn record(i: u64, dim: usize) -> Record {
        Record {
            detector_id: 3,
            frame_id: i,
            capture_ns: 1000 + i,
            bbox: [0.0, 1.0, 2.0, 3.0],
            score: 0.5,
            label: (i % 3) as u32,
            verdict: Verdict {
                max_log_likelihood: -(i as f32),
                best_class: 1,
                predicted_class: (i % 3) as u32,
                flags: 0,
            },
            model_id: 42,
            logits: (0..dim).map(|j| (i * 10 + j as u64) as f32).collect(),
        }
    }

    #[test]
    fn a_segment_reads_back_with_the_offline_reader() {
        let dir = tempfile::tempdir().unwrap();
        let mut seg = Segment::new(3);
        for i in 0..5 {
            seg.push(&record(i, 3));
        }
        let mut rot = Rotation::new(dir.path(), 1 << 30);
        assert_eq!(rot.write(&seg).deleted, 0);
        let files = segments(dir.path());
        assert_eq!(files.len(), 1);
        let d = Detections::load(&files[0].0).unwrap();
        assert_eq!(d.dim, 3);
        assert_eq!(
            d.logits,
            (0..5)
                .flat_map(|i| (0..3).map(move |j| (i * 10 + j) as f64))
                .collect::<Vec<_>>()
        );
        assert_eq!(d.labels.unwrap(), vec![0, 1, 2, 0, 1]);
        assert_eq!(d.scores.unwrap(), vec![0.5; 5]);
    }

    #[test]
    fn npy_headers_align_the_data_to_64_bytes() {
        for shape in [&[0usize][..], &[7], &[123456, 81], &[1, 4]] {
            let h = npy_header("<f4", shape);
            assert_eq!(h.len() % 64, 0, "{shape:?}");
            assert_eq!(*h.last().unwrap(), b'\n');
        }
    }

    #[test]
    fn rotation_deletes_the_oldest_but_never_the_newest() {
        let dir = tempfile::tempdir().unwrap();
        let mut seg = Segment::new(16);
        for i in 0..100 {
            seg.push(&record(i, 16));
        }
        let one = seg.to_npz().unwrap().len() as u64;
        let mut rot = Rotation::new(dir.path(), one * 3);
        let deleted: u64 = (0..5).map(|_| rot.write(&seg).deleted).sum();
        assert_eq!(deleted, 2);
        let mut names: Vec<PathBuf> = segments(dir.path()).into_iter().map(|f| f.0).collect();
        names.sort();
        assert_eq!(names.len(), 3);
        assert!(names[2].to_string_lossy().ends_with("-000000000004.npz"));
        assert!(names[0].to_string_lossy().ends_with("-000000000002.npz"));
        // A cap below one segment keeps the newest alone.
        let mut tiny = Rotation::new(dir.path(), 1);
        assert_eq!(tiny.write(&seg).files, 1);
        assert_eq!(segments(dir.path()).len(), 1);
    }

    #[test]
    fn rotation_leaves_a_users_files_alone() {
        let dir = tempfile::tempdir().unwrap();
        let mut seg = Segment::new(4);
        for i in 0..50 {
            seg.push(&record(i, 4));
        }
        let mut rot = Rotation::new(dir.path(), 1);
        rot.write(&seg);
        let name = segments(dir.path())[0].0.clone();
        let stem = name.file_stem().unwrap().to_string_lossy().to_string();
        let mine = [
            format!("{stem}-labelled.npz"),
            format!("{stem}.npz.bak"),
            "harvest-mine.npz".to_string(),
            format!("{stem}-1.npz"),
        ];
        for m in &mine {
            std::fs::copy(&name, dir.path().join(m)).unwrap();
        }
        for _ in 0..3 {
            assert!(rot.write(&seg).deleted <= 1);
        }
        for m in &mine {
            assert!(dir.path().join(m).exists(), "{m} was deleted");
        }
        assert_eq!(segments(dir.path()).len(), 1);
    }

    #[test]
    fn only_the_writers_own_temporaries_are_stale_ones() {
        let seg = "harvest-1734567890123-42-000000000007.npz";
        assert_eq!(
            temporary_of_segment(&format!(".gmmdet-Ab3xZ9-{seg}")),
            Some(42)
        );
        for not in [
            format!(".labelled-{seg}"),
            format!(".gmmdet--{seg}"),
            format!(".gmmdet-Ab3xZ9-{seg}.bak"),
            format!(".gmmdet-Ab3xZ9-x{seg}"),
            seg.to_string(),
        ] {
            assert_eq!(temporary_of_segment(&not), None, "{not}");
        }
    }

    #[test]
    fn segment_names_are_recognised_exactly() {
        assert!(is_segment_name("harvest-1734567890123-42-000000000007.npz"));
        for not in [
            "harvest-1734567890123-42-000000000007-labelled.npz",
            "harvest-1734567890123-42-7.npz",
            "harvest-173456789012-42-000000000007.npz",
            "harvest--42-000000000007.npz",
            "harvest-1734567890123-x-000000000007.npz",
            ".harvest-1734567890123-42-000000000007.npz",
            "harvest-1734567890123-42-000000000007.npz.tmp",
        ] {
            assert!(!is_segment_name(not), "{not}");
        }
    }

    #[test]
    fn a_part_is_those_records() {
        let mut seg = Segment::new(3);
        for i in 0..6 {
            seg.push(&record(i, 3));
        }
        let p = seg.part(2..5);
        let mut want = Segment::new(3);
        for i in 2..5 {
            want.push(&record(i, 3));
        }
        assert_eq!(p.to_npz().unwrap(), want.to_npz().unwrap());
    }
}
