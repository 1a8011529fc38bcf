//! `serve --record DIR`: harvesting the detections the scorer rejects (or all of them), so that
//! people can label them and refit: the paper's open-set error harvesting.
//!
//! The hot loop copies each recorded detection into a lock-free single-producer ring
//! ([`Recorder::record`]: no allocation, no lock, no syscall); when the ring is full the record is
//! dropped and counted, and the scorer never waits. A writer thread empties the ring into
//! segments, each written to a temporary file and renamed into place
//! (`harvest-<unix ms>-<pid>-<n>.npz`), so a reader never sees a torn file; a segment is closed
//! when it is large or old enough, and when the scorer stops; large is at most a quarter of the
//! cap and of the room the disk has, so segments fit a small disk. The oldest segments are
//! deleted when the directory's segments exceed the size cap, or when the disk is full and that
//! makes room ([`segment::Rotation`]). The files are `.npz` archives with the keys
//! the offline tools read (`logits`, `labels`, `scores`) and the record's context beside them
//! ([`segment`]).

mod ring;
pub mod segment;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use ring::Row;
use segment::{Rotation, Segment};

#[derive(Debug, thiserror::Error)]
pub enum HarvestError {
    #[error("--record {}: {cause}", dir.display())]
    Dir { dir: PathBuf, cause: String },
    #[error("--record-max-mb must be at least 1, got {0}")]
    Cap(u64),
    #[error("starting the harvest writer: {0}")]
    Thread(String),
}

/// What to record, and where.
#[derive(Debug, Clone)]
pub struct HarvestOptions {
    pub dir: PathBuf,
    /// Every detection of scored batches, not only the rejected ones.
    pub all: bool,
    /// Most bytes the directory's segments may hold; the oldest go first.
    pub max_bytes: u64,
}

/// Ring capacity in records: a burst this long is absorbed while the writer is busy.
const RING_RECORDS: usize = 1 << 14;
/// A segment is closed at this many bytes of logits and context, or at this age.
const SEGMENT_BYTES: u64 = 8 << 20;
/// The least a segment holds before it is closed for its size.
const MIN_SEGMENT_BYTES: u64 = 64 << 10;
const SEGMENT_AGE: Duration = Duration::from_secs(2);
/// How long the writer sleeps when the ring is empty.
const WRITER_POLL: Duration = Duration::from_millis(5);

/// What the writer did (the hot loop's own counts are in `ServeTotals`).
#[derive(Debug, Default)]
pub struct WriterCounts {
    pub written: AtomicU64,
    /// Records of segments that could not be written (a full disk, a removed directory).
    pub lost_writing: AtomicU64,
    pub segments: AtomicU64,
    /// Segments deleted to stay under the size cap or to make room on a full disk.
    pub rotated_out: AtomicU64,
}

/// The hot loop's end: copies rows into the ring.
#[derive(Debug)]
pub struct Recorder {
    producer: rtrb::Producer<u32>,
    all: bool,
    dim: usize,
    /// Scratch for one record's words, allocated once.
    words: Vec<u32>,
}

/// The writer thread; dropping it (after the [`Recorder`]) drains the ring, closes the last
/// segment and joins.
#[derive(Debug)]
pub struct Writer {
    handle: Option<JoinHandle<()>>,
    counts: Arc<WriterCounts>,
}

/// Starts recording rows of `dim` logits (the served D, which a reload cannot change): checks
/// the directory, starts the writer.
pub fn start(opts: HarvestOptions, dim: usize) -> Result<(Recorder, Writer), HarvestError> {
    if opts.max_bytes == 0 {
        return Err(HarvestError::Cap(0));
    }
    prepare_dir(&opts.dir)?;
    segment::remove_stale_temporaries(&opts.dir);
    let words = ring::words_per_record(dim);
    let (producer, consumer) = rtrb::RingBuffer::new(RING_RECORDS * words);
    let counts = Arc::new(WriterCounts::default());
    let writer_counts = Arc::clone(&counts);
    let o = opts.clone();
    let handle = std::thread::Builder::new()
        .name("gmmdet-harvest".into())
        .spawn(move || write_segments(consumer, &o, dim, &writer_counts))
        .map_err(|e| HarvestError::Thread(e.to_string()))?;
    Ok((
        Recorder {
            producer,
            all: opts.all,
            dim,
            words: vec![0; words],
        },
        Writer {
            handle: Some(handle),
            counts,
        },
    ))
}

/// Creates the directory if needed and proves it writable with a probe file.
fn prepare_dir(dir: &Path) -> Result<(), HarvestError> {
    let err = |cause: String| HarvestError::Dir {
        dir: dir.to_owned(),
        cause,
    };
    std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    if !dir.is_dir() {
        return Err(err("not a directory".into()));
    }
    tempfile::Builder::new()
        .prefix(".gmmdet-probe")
        .tempfile_in(dir)
        .map(drop)
        .map_err(|e| err(format!("not writable: {e}")))
}

impl Recorder {
    /// Whether a row with this verdict is recorded.
    pub fn wants(&self, accepted: bool) -> bool {
        self.all || !accepted
    }

    /// Copies one row into the ring; false when the ring is full (the row is dropped). The row's
    /// logits must have the served D.
    pub fn record(&mut self, row: &Row) -> bool {
        if row.logits.len() != self.dim || self.producer.slots() < self.words.len() {
            return false;
        }
        ring::encode(row, &mut self.words);
        self.producer.push_entire_slice(&self.words).is_ok()
    }
}

impl Writer {
    /// The writer's counts, shared with whoever reports them.
    pub fn counts(&self) -> Arc<WriterCounts> {
        Arc::clone(&self.counts)
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The writer thread: ring -> segments -> files, until the recorder is gone and the ring empty.
fn write_segments(
    mut ring: rtrb::Consumer<u32>,
    o: &HarvestOptions,
    dim: usize,
    counts: &WriterCounts,
) {
    let mut rotation = Rotation::new(&o.dir, o.max_bytes);
    let mut seg = Segment::new(dim);
    let mut opened = Instant::now();
    let mut limit = segment_limit(o.max_bytes, rotation.room(), segment::file_size_limit());
    let mut words = vec![0u32; ring::words_per_record(dim)];
    loop {
        let done = ring.is_abandoned();
        let mut took = 0;
        while ring.pop_entire_slice(&mut words).is_ok() {
            if seg.is_empty() {
                opened = Instant::now(); // a segment's age counts from its first record
            }
            seg.push(&ring::decode(&words, dim));
            took += 1;
            if seg.bytes() >= limit {
                break;
            }
        }
        let full = seg.bytes() >= limit;
        if !seg.is_empty() && (full || done || opened.elapsed() >= SEGMENT_AGE) {
            close_segment(&mut seg, &mut rotation, counts);
            opened = Instant::now();
            limit = segment_limit(o.max_bytes, rotation.room(), segment::file_size_limit());
        }
        if done && took == 0 && ring.is_empty() {
            return;
        }
        if took == 0 {
            std::thread::sleep(WRITER_POLL);
        }
    }
}

/// The size at which a segment is closed: [`SEGMENT_BYTES`], or a quarter of the cap or of the
/// room the directory has (free space and its segments), or half the file-size limit, when that
/// is less; never below [`MIN_SEGMENT_BYTES`] (a full disk would otherwise close a segment at
/// every record).
fn segment_limit(max_bytes: u64, room: u64, file_limit: Option<u64>) -> u64 {
    SEGMENT_BYTES
        .min(max_bytes / 4)
        .min(room / 4)
        .min(file_limit.map_or(u64::MAX, |l| l / 2))
        .max(MIN_SEGMENT_BYTES)
}

/// Writes the segment (temporary file, then rename; in parts if the disk needs), counts what
/// was written, deleted and lost, and rotates the directory.
fn close_segment(seg: &mut Segment, rotation: &mut Rotation, counts: &WriterCounts) {
    let w = rotation.write(seg);
    counts.written.fetch_add(w.records, Ordering::Relaxed);
    counts.segments.fetch_add(w.files, Ordering::Relaxed);
    counts.rotated_out.fetch_add(w.deleted, Ordering::Relaxed);
    counts.lost_writing.fetch_add(w.lost, Ordering::Relaxed);
    if let Some(e) = w.error {
        tracing::warn!("harvest: {} records not written: {e}", w.lost);
    }
    seg.clear();
}
