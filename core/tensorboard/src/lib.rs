//! TensorBoard event files for wmrun, so `tensorboard --logdir runs` shows a run's training
//! scalars and images.
//!
//! An event file is a sequence of TFRecords, each holding one protobuf `Event`. The few
//! messages involved are encoded by hand (no protobuf dependency):
//!
//! ```text
//! Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
//! Summary { repeated Value value = 1; }
//! Value   { string tag = 1; float simple_value = 2; Image image = 4; }
//! Image   { int32 height = 1; int32 width = 2; int32 colorspace = 3; bytes encoded_image_string = 4; }
//! ```
//!
//! and every record is framed as: the data's length (`u64`, little-endian), the masked CRC-32C
//! of those 8 bytes, the data, the masked CRC-32C of the data (mask: rotate right by 15 bits,
//! then add `0xa282ead8`).
//!
//! ```no_run
//! # fn main() -> std::io::Result<()> {
//! let mut tb = wm_tensorboard::EventWriter::create(std::path::Path::new("runs/my-run"))?;
//! tb.scalar("loss/total", 1, 0.25)?;
//! tb.scalars(2, &[("loss/total", 0.2), ("return/mean", 13.0)])?;
//! tb.flush()?;
//! # Ok(())
//! # }
//! ```
//!
//! [`read_events`] reads such files back (verifying both checksums of every record).

#![forbid(unsafe_code)]
#![warn(missing_docs)]

mod proto;

use proto::{Fields, Wire};
use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, BufWriter, ErrorKind, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// The `file_version` of the first event of every file written: the event format version that
/// TensorBoard expects.
pub const FILE_VERSION: &str = "brain.Event:2";

const MASK_DELTA: u32 = 0xa282_ead8;
const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

/// The masked CRC-32C (Castagnoli) that TFRecord framing stores.
fn masked_crc32c(data: &[u8]) -> u32 {
    crc32c::crc32c(data).rotate_right(15).wrapping_add(MASK_DELTA)
}

/// An error of kind `kind` whose message starts with `path`.
fn path_error(kind: ErrorKind, path: &Path, msg: impl std::fmt::Display) -> io::Error {
    io::Error::new(kind, format!("{}: {msg}", path.display()))
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// This machine's name, reduced to characters that are safe in a file name.
fn hostname() -> String {
    let raw = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .unwrap_or_default();
    let name: String = raw
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() { "localhost".into() } else { name }
}

/// Writes one TensorBoard event file.
///
/// Events are buffered; [`EventWriter::flush`] makes them visible to a running TensorBoard, and
/// dropping the writer flushes too (ignoring errors: call `flush` to see them).
#[derive(Debug)]
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates `logdir` (and its parents) if needed and, in it, a new event file
    /// `events.out.tfevents.<unix seconds>.<hostname>.wmrun`, whose first event carries the file
    /// version [`FILE_VERSION`]. An existing file is never overwritten: if that name is taken
    /// (two writers in the same second), the name gets a suffix `.2`, `.3`, ...
    pub fn create(logdir: &Path) -> io::Result<EventWriter> {
        std::fs::create_dir_all(logdir).map_err(|e| path_error(e.kind(), logdir, format!("cannot create: {e}")))?;
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let base = format!("events.out.tfevents.{secs}.{}.wmrun", hostname());
        let mut n = 1;
        let (file, path) = loop {
            let name = if n == 1 { base.clone() } else { format!("{base}.{n}") };
            let path = logdir.join(name);
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(path_error(e.kind(), &path, format!("cannot create: {e}"))),
            }
        };
        let mut writer = EventWriter {
            out: BufWriter::new(file),
            path,
        };
        let mut event = Vec::new();
        proto::double_field(&mut event, 1, wall_time());
        proto::varint_field(&mut event, 2, 0);
        proto::bytes_field(&mut event, 3, FILE_VERSION.as_bytes());
        writer.write_record(&event)?;
        // At once on disk, so the run shows up in TensorBoard before its first flush.
        writer.flush()?;
        Ok(writer)
    }

    /// The path of the event file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Logs `value` (stored as an `f32`, as TensorBoard keeps scalars) under `tag` at `step`.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.scalars(step, &[(tag, value)])
    }

    /// Logs several `(tag, value)` scalars of one step as one event. An empty slice writes nothing.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        if values.is_empty() {
            return Ok(());
        }
        let mut summary = Vec::new();
        for (tag, v) in values {
            let mut value = Vec::new();
            proto::bytes_field(&mut value, 1, tag.as_bytes());
            proto::float_field(&mut value, 2, *v as f32);
            proto::bytes_field(&mut summary, 1, &value);
        }
        self.write_summary(step, &summary)
    }

    /// Logs a PNG image under `tag` at `step`. `height`, `width` and `channels` (1 grey,
    /// 2 grey + alpha, 3 RGB, 4 RGBA) describe the picture, as TensorBoard wants them stated
    /// besides the encoded bytes. Errors (`InvalidInput`) when `png` is not a PNG, a size is 0
    /// or does not fit an `int32`, or `channels` is not 1 to 4.
    pub fn image_png(
        &mut self,
        tag: &str,
        step: i64,
        png: &[u8],
        height: u32,
        width: u32,
        channels: u32,
    ) -> io::Result<()> {
        if !png.starts_with(PNG_SIGNATURE) {
            return Err(io::Error::new(
                ErrorKind::InvalidInput,
                format!("image `{tag}`: the bytes are not a PNG (no PNG signature)"),
            ));
        }
        self.image(tag, step, png, height, width, channels)
    }

    /// Logs an animated GIF under `tag` at `step`, which TensorBoard's image dashboard plays
    /// (an episode, say). `height` and `width` are its size; its frames are RGB. Errors
    /// (`InvalidInput`) when `gif` is not a GIF or a size is 0 or does not fit an `int32`.
    pub fn image_gif(&mut self, tag: &str, step: i64, gif: &[u8], height: u32, width: u32) -> io::Result<()> {
        if !(gif.starts_with(b"GIF89a") || gif.starts_with(b"GIF87a")) {
            return Err(io::Error::new(
                ErrorKind::InvalidInput,
                format!("image `{tag}`: the bytes are not a GIF (no GIF signature)"),
            ));
        }
        self.image(tag, step, gif, height, width, 3)
    }

    /// Logs encoded image bytes (the `Summary.Image` message).
    fn image(&mut self, tag: &str, step: i64, bytes: &[u8], height: u32, width: u32, channels: u32) -> io::Result<()> {
        let invalid = |msg: String| Err(io::Error::new(ErrorKind::InvalidInput, format!("image `{tag}`: {msg}")));
        if height == 0 || width == 0 || height > i32::MAX as u32 || width > i32::MAX as u32 {
            return invalid(format!("size {height}x{width} is not between 1 and 2^31 - 1"));
        }
        if !(1..=4).contains(&channels) {
            return invalid(format!("{channels} channels; 1 to 4 are possible"));
        }
        let mut image = Vec::new();
        proto::varint_field(&mut image, 1, i64::from(height));
        proto::varint_field(&mut image, 2, i64::from(width));
        proto::varint_field(&mut image, 3, i64::from(channels));
        proto::bytes_field(&mut image, 4, bytes);
        let mut value = Vec::new();
        proto::bytes_field(&mut value, 1, tag.as_bytes());
        proto::bytes_field(&mut value, 4, &image);
        let mut summary = Vec::new();
        proto::bytes_field(&mut summary, 1, &value);
        self.write_summary(step, &summary)
    }

    /// Writes the buffered events to the file.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out
            .flush()
            .map_err(|e| path_error(e.kind(), &self.path, format!("cannot write: {e}")))
    }

    fn write_summary(&mut self, step: i64, summary: &[u8]) -> io::Result<()> {
        let mut event = Vec::with_capacity(summary.len() + 24);
        proto::double_field(&mut event, 1, wall_time());
        proto::varint_field(&mut event, 2, step);
        proto::bytes_field(&mut event, 5, summary);
        self.write_record(&event)
    }

    fn write_record(&mut self, data: &[u8]) -> io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        let mut head = [0u8; 12];
        head[..8].copy_from_slice(&len);
        head[8..].copy_from_slice(&masked_crc32c(&len).to_le_bytes());
        let out = &mut self.out;
        out.write_all(&head)
            .and_then(|()| out.write_all(data))
            .and_then(|()| out.write_all(&masked_crc32c(data).to_le_bytes()))
            .map_err(|e| path_error(e.kind(), &self.path, format!("cannot write: {e}")))
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// One event of an event file, as [`read_events`] returns it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Event {
    /// Seconds since the Unix epoch when the event was written.
    pub wall_time: f64,
    /// The training step it belongs to.
    pub step: i64,
    /// The file version, which the first event of a file carries (and no other).
    pub file_version: Option<String>,
    /// `(tag, value)` of every scalar of the event.
    pub scalars: Vec<(String, f32)>,
    /// `(tag, height, width, encoded image)` of every image of the event.
    pub images: Vec<(String, u32, u32, Vec<u8>)>,
}

/// Reads every event of the event file `path`, checking both checksums of every record.
///
/// A checksum that does not match, a record cut short (as by a crash while writing) or a
/// malformed message is an error naming the file and the byte offset of the record (kind
/// `InvalidData`, or `UnexpectedEof` for a truncated file). Values other than scalars and
/// images (histograms, tensors, ...) are skipped.
pub fn read_events(path: impl AsRef<Path>) -> io::Result<Vec<Event>> {
    let path = path.as_ref();
    let file = File::open(path).map_err(|e| path_error(e.kind(), path, format!("cannot open: {e}")))?;
    let size = file
        .metadata()
        .map_err(|e| path_error(e.kind(), path, format!("cannot read: {e}")))?
        .len();
    let mut r = BufReader::new(file);
    let mut events = Vec::new();
    let mut offset = 0u64;
    let truncated = |offset: u64, what: &str| {
        path_error(
            ErrorKind::UnexpectedEof,
            path,
            format!("truncated event file: the record at byte {offset} ends inside its {what} (file size {size})"),
        )
    };
    let corrupt = |offset: u64, what: String| {
        path_error(
            ErrorKind::InvalidData,
            path,
            format!("corrupt record at byte {offset}: {what}"),
        )
    };
    let mut head = [0u8; 12];
    loop {
        let got = read_up_to(&mut r, &mut head).map_err(|e| path_error(e.kind(), path, format!("cannot read: {e}")))?;
        if got == 0 {
            break;
        }
        if got < head.len() {
            return Err(truncated(offset, "length header"));
        }
        let (len_bytes, crc) = head.split_at(8);
        if masked_crc32c(len_bytes) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(corrupt(offset, "the checksum of the length does not match".into()));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        if len > size.saturating_sub(offset + 12) {
            return Err(truncated(offset, &format!("data ({len} bytes)")));
        }
        let mut data = vec![0u8; len as usize];
        if read_up_to(&mut r, &mut data).map_err(|e| path_error(e.kind(), path, format!("cannot read: {e}")))?
            < data.len()
        {
            return Err(truncated(offset, &format!("data ({len} bytes)")));
        }
        let mut crc = [0u8; 4];
        if read_up_to(&mut r, &mut crc).map_err(|e| path_error(e.kind(), path, format!("cannot read: {e}")))?
            < crc.len()
        {
            return Err(truncated(offset, "data checksum"));
        }
        if masked_crc32c(&data) != u32::from_le_bytes(crc) {
            return Err(corrupt(offset, "the checksum of the data does not match".into()));
        }
        events.push(decode_event(&data).map_err(|e| corrupt(offset, format!("a malformed Event message: {e}")))?);
        offset += 16 + len;
    }
    Ok(events)
}

/// Reads into `buf` until it is full or the reader ends; the number of bytes read.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn wrong_type(message: &str, field: u64) -> String {
    format!("field {field} of {message} has an unexpected wire type")
}

fn utf8(b: &[u8], what: &str) -> Result<String, String> {
    String::from_utf8(b.to_vec()).map_err(|_| format!("{what} is not UTF-8"))
}

fn decode_event(buf: &[u8]) -> Result<Event, String> {
    let mut ev = Event::default();
    let mut fields = Fields::new(buf);
    while let Some((field, wire)) = fields.next_field()? {
        match (field, wire) {
            (1, Wire::Fixed64(b)) => ev.wall_time = f64::from_le_bytes(b),
            (2, Wire::Varint(v)) => ev.step = v as i64,
            (3, Wire::Bytes(b)) => ev.file_version = Some(utf8(b, "file_version")?),
            (5, Wire::Bytes(b)) => decode_summary(b, &mut ev)?,
            (1 | 2 | 3 | 5, _) => return Err(wrong_type("Event", field)),
            _ => {}
        }
    }
    Ok(ev)
}

fn decode_summary(buf: &[u8], ev: &mut Event) -> Result<(), String> {
    let mut fields = Fields::new(buf);
    while let Some((field, wire)) = fields.next_field()? {
        match (field, wire) {
            (1, Wire::Bytes(b)) => decode_value(b, ev)?,
            (1, _) => return Err(wrong_type("Summary", field)),
            _ => {}
        }
    }
    Ok(())
}

fn decode_value(buf: &[u8], ev: &mut Event) -> Result<(), String> {
    let mut tag = String::new();
    let mut simple = None;
    let mut image = None;
    let mut fields = Fields::new(buf);
    while let Some((field, wire)) = fields.next_field()? {
        match (field, wire) {
            (1, Wire::Bytes(b)) => tag = utf8(b, "a tag")?,
            (2, Wire::Fixed32(b)) => simple = Some(f32::from_le_bytes(b)),
            (4, Wire::Bytes(b)) => image = Some(decode_image(b)?),
            (1 | 2 | 4, _) => return Err(wrong_type("Summary.Value", field)),
            _ => {}
        }
    }
    if let Some(v) = simple {
        ev.scalars.push((tag, v));
    } else if let Some((h, w, png)) = image {
        ev.images.push((tag, h, w, png));
    }
    Ok(())
}

fn decode_image(buf: &[u8]) -> Result<(u32, u32, Vec<u8>), String> {
    let (mut h, mut w, mut png) = (0, 0, Vec::new());
    let size = |v: u64, what: &str| u32::try_from(v).map_err(|_| format!("image {what} {} is out of range", v as i64));
    let mut fields = Fields::new(buf);
    while let Some((field, wire)) = fields.next_field()? {
        match (field, wire) {
            (1, Wire::Varint(v)) => h = size(v, "height")?,
            (2, Wire::Varint(v)) => w = size(v, "width")?,
            (3, Wire::Varint(_)) => {}
            (4, Wire::Bytes(b)) => png = b.to_vec(),
            (1..=4, _) => return Err(wrong_type("Summary.Image", field)),
            _ => {}
        }
    }
    Ok((h, w, png))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The smallest valid PNG signature plus junk: enough for the writer, which checks only the
    /// signature (the integration tests use real PNGs).
    fn fake_png() -> Vec<u8> {
        let mut b = PNG_SIGNATURE.to_vec();
        b.extend_from_slice(b"rest of a png");
        b
    }

    fn write_sample(dir: &Path) -> PathBuf {
        let mut w = EventWriter::create(dir).unwrap();
        w.scalar("loss/total", 3, 0.25).unwrap();
        w.scalars(4, &[("loss/total", 0.125), ("return/mean", -13.5)]).unwrap();
        w.scalars(5, &[]).unwrap();
        w.image_png("frames/reconstructions", 4, &fake_png(), 64, 128, 3)
            .unwrap();
        w.scalar("negative/step", -7, f64::from(f32::MAX) * 4.0).unwrap();
        w.path().to_path_buf()
    }

    #[test]
    fn crc32c_of_the_check_vector() {
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        // Masked: rotated right by 15 bits (0x2507c60d), plus 0xa282ead8.
        assert_eq!(masked_crc32c(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn round_trip_and_file_name() {
        let dir = tempfile::tempdir().unwrap();
        let logdir = dir.path().join("runs").join("a");
        let before = wall_time();
        let path = write_sample(&logdir);
        let after = wall_time();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        assert!(
            name.starts_with("events.out.tfevents.") && name.ends_with(".wmrun"),
            "{name}"
        );
        assert_eq!(path.parent().unwrap(), logdir);

        let events = read_events(&path).unwrap();
        assert_eq!(events.len(), 5, "{events:?}");
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        assert!(events[0].scalars.is_empty() && events[0].images.is_empty());
        for (i, e) in events.iter().enumerate() {
            assert!(e.wall_time >= before && e.wall_time <= after, "{e:?}");
            assert_eq!(e.file_version.is_some(), i == 0);
        }
        assert_eq!(
            (events[1].step, events[1].scalars.clone()),
            (3, vec![("loss/total".into(), 0.25)])
        );
        assert_eq!(
            (events[2].step, events[2].scalars.clone()),
            (4, vec![("loss/total".into(), 0.125), ("return/mean".into(), -13.5)])
        );
        assert_eq!(events[3].step, 4);
        assert_eq!(
            events[3].images,
            vec![("frames/reconstructions".into(), 64, 128, fake_png())]
        );
        assert_eq!(events[4].step, -7);
        assert_eq!(events[4].scalars, vec![("negative/step".into(), f32::INFINITY)]);

        // A second writer in the same second gets its own file.
        let other = EventWriter::create(&logdir).unwrap();
        assert_ne!(other.path(), path);
        drop(other);
        assert_eq!(read_events(&path).unwrap(), events);
    }

    #[test]
    fn dropping_the_writer_flushes() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        let path = w.path().to_path_buf();
        w.scalar("x", 1, 1.0).unwrap();
        assert_eq!(read_events(&path).unwrap().len(), 1, "buffered until a flush");
        w.flush().unwrap();
        assert_eq!(read_events(&path).unwrap().len(), 2);
        w.scalar("x", 2, 2.0).unwrap();
        drop(w);
        assert_eq!(read_events(&path).unwrap().len(), 3);
    }

    #[test]
    fn every_flipped_byte_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_sample(dir.path());
        let good = std::fs::read(&path).unwrap();
        let bad = dir.path().join("bad.tfevents");
        for i in 0..good.len() {
            let mut b = good.clone();
            b[i] ^= 0x04;
            std::fs::write(&bad, &b).unwrap();
            let err = read_events(&bad).expect_err(&format!("flipped byte {i}"));
            let msg = err.to_string();
            assert!(msg.contains("bad.tfevents"), "{msg}");
            assert!(msg.contains("checksum"), "byte {i}: {msg}");
        }
    }

    #[test]
    fn a_flipped_data_byte_names_the_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_sample(dir.path());
        let mut b = std::fs::read(&path).unwrap();
        let first = 16 + u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        b[first + 12 + 3] ^= 0xff;
        std::fs::write(&path, &b).unwrap();
        let err = read_events(&path).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidData);
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("corrupt record at byte {first}"))
                && msg.contains("checksum of the data does not match"),
            "{msg}"
        );
    }

    #[test]
    fn a_truncated_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_sample(dir.path());
        let good = std::fs::read(&path).unwrap();
        let n_good = read_events(&path).unwrap().len();
        // Every cut inside a record is an error; cuts between records leave the events before.
        let mut boundaries = vec![0];
        while *boundaries.last().unwrap() < good.len() {
            let at = *boundaries.last().unwrap();
            boundaries.push(at + 16 + u64::from_le_bytes(good[at..at + 8].try_into().unwrap()) as usize);
        }
        assert_eq!(boundaries.len(), n_good + 1);
        for cut in 0..good.len() {
            std::fs::write(&path, &good[..cut]).unwrap();
            match boundaries.iter().position(|&b| b == cut) {
                Some(k) => assert_eq!(read_events(&path).unwrap().len(), k),
                None => {
                    let err = read_events(&path).expect_err(&format!("cut at {cut}"));
                    assert_eq!(err.kind(), ErrorKind::UnexpectedEof);
                    let msg = err.to_string();
                    assert!(
                        msg.starts_with(&path.display().to_string()) && msg.contains("truncated"),
                        "{msg}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_well_framed_but_malformed_message_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("events.out.tfevents.0.x");
        // A record whose data is a truncated varint, with correct checksums.
        let data = [0x10u8, 0x80];
        let len = (data.len() as u64).to_le_bytes();
        let mut b = len.to_vec();
        b.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
        b.extend_from_slice(&data);
        b.extend_from_slice(&masked_crc32c(&data).to_le_bytes());
        std::fs::write(&path, &b).unwrap();
        let msg = read_events(&path).unwrap_err().to_string();
        assert!(msg.contains("malformed Event") && msg.contains("varint"), "{msg}");
    }

    #[test]
    fn gifs_are_logged_as_images() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        let gif = b"GIF89a and then frames".to_vec();
        w.image_gif("eval/episode", 20, &gif, 96, 64).unwrap();
        let path = w.path().to_path_buf();
        drop(w);
        let events = read_events(&path).unwrap();
        assert_eq!(events[1].step, 20);
        assert_eq!(events[1].images, vec![("eval/episode".into(), 96, 64, gif)]);
    }

    #[test]
    fn bad_images_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        let png = fake_png();
        assert!(w.image_png("a", 0, b"GIF89a", 1, 1, 3).is_err());
        assert!(w.image_png("a", 0, &png, 0, 1, 3).is_err());
        assert!(w.image_png("a", 0, &png, 1, u32::MAX, 3).is_err());
        assert!(w.image_gif("a", 0, &png, 1, 1).is_err());
        assert!(w.image_gif("a", 0, b"GIF89a", 0, 1).is_err());
        let err = w.image_png("a", 0, &png, 1, 1, 5).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidInput);
        assert!(err.to_string().contains("image `a`"), "{err}");
        let path = w.path().to_path_buf();
        drop(w);
        assert_eq!(
            read_events(&path).unwrap().len(),
            1,
            "nothing written for refused images"
        );
    }

    #[test]
    fn a_missing_file_is_an_error_naming_it() {
        let err = read_events("/nonexistent/events.out.tfevents.1").unwrap_err();
        assert_eq!(err.kind(), ErrorKind::NotFound);
        assert!(err.to_string().contains("/nonexistent/events.out.tfevents.1"), "{err}");
    }
}
