//! Rollout datasets on disk: a directory of chunk files, each holding whole episodes
//! (observations, actions, rewards, terminations), written atomically so a crash never
//! leaves a half-written chunk, and appended to by writing more chunks.
//!
//! A chunk `chunk-NNNNNN.safetensors` is a [safetensors](https://huggingface.co/docs/safetensors)
//! file, so numpy, PyTorch or any safetensors reader opens it without wmrun
//! (`wmrun.load_dataset(dir)` in Python). Its tensors hold the chunk's episodes one after
//! another:
//!
//! | tensor | shape | dtype |
//! | --- | --- | --- |
//! | `observations` | `[sum(len + 1), O...]` (each episode's observations, its final one included) | the observation space's |
//! | `actions` | `[sum(len), A...]` | the action space's |
//! | `rewards` | `[sum(len)]` | `F32` |
//! | `terminated` | `[sum(len)]`, 1 on the last step of a terminated episode | `U8` |
//! | `episode_lengths` | `[episodes]`, the steps of each episode | `I64` |
//!
//! and its metadata `format = "wmrun-dataset-v2"` and `header`, the [`ChunkHeader`] as JSON.
//! A reader checks every size against the header, so a truncated or corrupt chunk is an
//! error naming the file, and the other chunks stay usable.
//!
//! Chunks of the first format (`chunk-NNNNNN.wmd`: the bytes `WMRUNDS1`, a `u32` header
//! length, the JSON header, then each episode's raw little-endian arrays) are still read;
//! [`upgrade`] rewrites a directory of them as safetensors (`wmrun upgrade-dataset DIR`).

use crate::space::Space;
use crate::tensor::{DType, Data, Tensor};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"WMRUNDS1";
/// The `format` of a safetensors chunk's metadata.
pub const FORMAT: &str = "wmrun-dataset-v2";
/// The extension of the chunks wmrun writes.
const EXT: &str = "safetensors";
/// The extension of the chunks of the first format, still read.
const LEGACY_EXT: &str = "wmd";
/// Largest safetensors header read (the safetensors crate's own limit).
const MAX_HEADER: u64 = 100_000_000;

/// One episode of a rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// `[len + 1, O...]` observations, from the first after reset to the final one.
    pub obs: Tensor,
    /// `[len, A...]` actions.
    pub actions: Tensor,
    /// `[len]` rewards.
    pub rewards: Vec<f32>,
    /// `[len]` 1 where the episode terminated (the last step of a terminated episode).
    pub terminated: Vec<u8>,
}

impl Episode {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True for an episode without steps.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// The header of a chunk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkHeader {
    /// Space of the observations.
    pub observation_space: Space,
    /// Space of the actions.
    pub action_space: Space,
    /// Steps of each episode in the chunk.
    pub episode_lengths: Vec<usize>,
    /// The env that produced it.
    pub env: String,
}

fn bytes_of(t: &Tensor) -> Vec<u8> {
    match t.data() {
        Data::U8(v) => v.clone(),
        Data::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        Data::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

fn tensor_from(bytes: &[u8], dtype: DType, shape: &[usize]) -> Result<Tensor> {
    let data = match dtype {
        DType::U8 => Data::U8(bytes.to_vec()),
        DType::F32 => Data::F32(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
        ),
        DType::I64 => Data::I64(
            bytes
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        ),
    };
    Tensor::new(shape, data)
}

fn with_lead(n: usize, space: &Space) -> Vec<usize> {
    std::iter::once(n).chain(space.shape()).collect()
}

fn st_dtype(d: DType) -> safetensors::Dtype {
    match d {
        DType::U8 => safetensors::Dtype::U8,
        DType::F32 => safetensors::Dtype::F32,
        DType::I64 => safetensors::Dtype::I64,
    }
}

/// One array of a chunk, as the safetensors writer takes it.
struct Raw {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &Raw {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Writes `episodes` as a new chunk file of `dir`, named one past the highest there, never
/// replacing a chunk (two writers that pick the same name: the second takes the next one).
/// Returns its path.
pub fn write_new_chunk(dir: &Path, header: &ChunkHeader, episodes: &[Episode]) -> Result<PathBuf> {
    let bytes = chunk_bytes(header, episodes)?;
    loop {
        let path = next_chunk_path(dir)?;
        if crate::write_new(&path, &bytes)? {
            return Ok(path);
        }
    }
}

/// Writes `episodes` as one chunk file at `path`, atomically.
pub fn write_chunk(path: &Path, header: &ChunkHeader, episodes: &[Episode]) -> Result<()> {
    crate::write_atomic(path, &chunk_bytes(header, episodes)?)
}

/// The bytes of a safetensors chunk of `episodes`.
fn chunk_bytes(header: &ChunkHeader, episodes: &[Episode]) -> Result<Vec<u8>> {
    let mut h = header.clone();
    h.episode_lengths = episodes.iter().map(|e| e.len()).collect();
    let (os, asp) = (&h.observation_space, &h.action_space);
    let steps: usize = h.episode_lengths.iter().sum();
    let mut obs = Vec::new();
    let mut actions = Vec::new();
    let mut rewards = Vec::with_capacity(4 * steps);
    let mut terminated = Vec::with_capacity(steps);
    for e in episodes {
        let n = e.len();
        if e.obs.shape() != with_lead(n + 1, os).as_slice()
            || e.actions.shape() != with_lead(n, asp).as_slice()
            || e.terminated.len() != n
            || e.obs.dtype() != os.dtype()
            || e.actions.dtype() != asp.dtype()
        {
            return Err(Error::Shape(format!(
                "episode of {n} steps with observations {:?} {:?} and actions {:?} {:?}, \
                 for spaces {os:?} and {asp:?}",
                e.obs.shape(),
                e.obs.dtype(),
                e.actions.shape(),
                e.actions.dtype()
            )));
        }
        obs.extend(bytes_of(&e.obs));
        actions.extend(bytes_of(&e.actions));
        rewards.extend(e.rewards.iter().flat_map(|r| r.to_le_bytes()));
        terminated.extend_from_slice(&e.terminated);
    }
    let lengths: Vec<u8> = h
        .episode_lengths
        .iter()
        .flat_map(|&n| (n as i64).to_le_bytes())
        .collect();
    let arrays = [
        (
            "observations",
            Raw {
                dtype: st_dtype(os.dtype()),
                shape: with_lead(steps + episodes.len(), os),
                bytes: obs,
            },
        ),
        (
            "actions",
            Raw {
                dtype: st_dtype(asp.dtype()),
                shape: with_lead(steps, asp),
                bytes: actions,
            },
        ),
        (
            "rewards",
            Raw {
                dtype: safetensors::Dtype::F32,
                shape: vec![steps],
                bytes: rewards,
            },
        ),
        (
            "terminated",
            Raw {
                dtype: safetensors::Dtype::U8,
                shape: vec![steps],
                bytes: terminated,
            },
        ),
        (
            "episode_lengths",
            Raw {
                dtype: safetensors::Dtype::I64,
                shape: vec![episodes.len()],
                bytes: lengths,
            },
        ),
    ];
    let metadata = std::collections::HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("header".to_string(), serde_json::to_string(&h)?),
    ]);
    safetensors::serialize(arrays.iter().map(|(n, r)| (*n, r)), Some(metadata))
        .map_err(|e| Error::Io(format!("cannot serialise a dataset chunk: {e}")))
}

fn bad_chunk(path: &Path, why: impl std::fmt::Display) -> Error {
    Error::Io(format!(
        "{} is not a valid dataset chunk: {why} (truncated or corrupt; the other chunks are unaffected)",
        path.display()
    ))
}

fn is_legacy(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == LEGACY_EXT)
}

/// Reads a chunk file (either format), checking every size against its header.
pub fn read_chunk(path: &Path) -> Result<(ChunkHeader, Vec<Episode>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    if is_legacy(path) || bytes.starts_with(MAGIC) {
        return read_legacy(path, &bytes);
    }
    let bad = |why: String| bad_chunk(path, why);
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("{e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("{e}")))?;
    let header = header_of(meta.metadata().as_ref()).map_err(bad)?;
    let (os, asp) = (&header.observation_space, &header.action_space);
    let lengths = &header.episode_lengths;
    let steps = lengths
        .iter()
        .try_fold(0usize, |a, &n| a.checked_add(n))
        .ok_or_else(|| bad("episode lengths overflow".into()))?;
    let obs_rows = steps
        .checked_add(lengths.len())
        .ok_or_else(|| bad("episode lengths overflow".into()))?;
    let get = |name: &str, dtype: DType, shape: Vec<usize>| -> Result<Vec<u8>> {
        let t = st.tensor(name).map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
        if t.dtype() != st_dtype(dtype) || t.shape() != shape.as_slice() {
            return Err(bad(format!(
                "tensor `{name}` is {:?} {:?} but the header describes {:?} {shape:?}",
                t.dtype(),
                t.shape(),
                st_dtype(dtype)
            )));
        }
        Ok(t.data().to_vec())
    };
    let obs = get("observations", os.dtype(), with_lead(obs_rows, os))?;
    let actions = get("actions", asp.dtype(), with_lead(steps, asp))?;
    let rewards = get("rewards", DType::F32, vec![steps])?;
    let terminated = get("terminated", DType::U8, vec![steps])?;
    let stored: Vec<i64> = get("episode_lengths", DType::I64, vec![lengths.len()])?
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    if stored.iter().zip(lengths).any(|(&a, &b)| a != b as i64) {
        return Err(bad(format!(
            "episode_lengths {stored:?} disagree with the header's {lengths:?}"
        )));
    }
    let (osz, asz) = (os.numel() * os.dtype().size(), asp.numel() * asp.dtype().size());
    let (mut o, mut a, mut r) = (0, 0, 0);
    let mut episodes = Vec::with_capacity(lengths.len());
    for &n in lengths {
        let ob = &obs[o..o + (n + 1) * osz];
        let ac = &actions[a..a + n * asz];
        episodes.push(Episode {
            obs: tensor_from(ob, os.dtype(), &with_lead(n + 1, os))?,
            actions: tensor_from(ac, asp.dtype(), &with_lead(n, asp))?,
            rewards: rewards[4 * r..4 * (r + n)]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
            terminated: terminated[r..r + n].to_vec(),
        });
        o += (n + 1) * osz;
        a += n * asz;
        r += n;
    }
    Ok((header, episodes))
}

/// The [`ChunkHeader`] in a safetensors chunk's metadata.
fn header_of(meta: Option<&std::collections::HashMap<String, String>>) -> std::result::Result<ChunkHeader, String> {
    let meta = meta.ok_or("it has no metadata (not a wmrun dataset chunk)")?;
    match meta.get("format").map(String::as_str) {
        Some(FORMAT) => {}
        other => return Err(format!("its format is {other:?}, not {FORMAT:?}")),
    }
    let header = meta.get("header").ok_or("its metadata has no header")?;
    serde_json::from_str(header).map_err(|e| format!("header: {e}"))
}

/// Reads a chunk of the first format (`WMRUNDS1`).
fn read_legacy(path: &Path, bytes: &[u8]) -> Result<(ChunkHeader, Vec<Episode>)> {
    let bad = |why: String| Error::Io(format!("{} is not a valid dataset chunk: {why}", path.display()));
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(bad("it does not start with WMRUNDS1".into()));
    }
    let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
    let body = bytes
        .get(12..12 + hlen)
        .ok_or_else(|| bad(format!("truncated header ({} bytes, header says {hlen})", bytes.len())))?;
    let header: ChunkHeader = serde_json::from_slice(body).map_err(|e| bad(format!("header: {e}")))?;
    let (os, asp) = (&header.observation_space, &header.action_space);
    let (osz, asz) = (os.numel() * os.dtype().size(), asp.numel() * asp.dtype().size());
    let expected = header.episode_lengths.iter().try_fold(12 + hlen, |acc: usize, &n| {
        let ep = (n.checked_add(1)?.checked_mul(osz)?)
            .checked_add(n.checked_mul(asz)?)?
            .checked_add(n.checked_mul(5)?)?;
        acc.checked_add(ep)
    });
    if expected != Some(bytes.len()) {
        return Err(bad(format!(
            "{} bytes but its header describes {} (truncated or corrupt; the other chunks are unaffected)",
            bytes.len(),
            expected.map_or("more than fit in memory".to_string(), |e| e.to_string())
        )));
    }
    let mut at = 12 + hlen;
    let mut take = |n: usize| {
        let s = &bytes[at..at + n];
        at += n;
        s
    };
    let mut episodes = Vec::with_capacity(header.episode_lengths.len());
    for &n in &header.episode_lengths {
        let obs = tensor_from(take((n + 1) * osz), os.dtype(), &with_lead(n + 1, os))?;
        let actions = tensor_from(take(n * asz), asp.dtype(), &with_lead(n, asp))?;
        let rewards = take(n * 4)
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        let terminated = take(n).to_vec();
        episodes.push(Episode {
            obs,
            actions,
            rewards,
            terminated,
        });
    }
    Ok((header, episodes))
}

/// Reads only the header of a chunk file (its episode lengths, spaces and env), without
/// reading its arrays.
pub fn read_header(path: &Path) -> Result<ChunkHeader> {
    use std::io::Read;
    let bad = |why: String| Error::Io(format!("{} is not a valid dataset chunk: {why}", path.display()));
    let mut f = std::fs::File::open(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let mut head = [0u8; 12];
    f.read_exact(&mut head[..8]).map_err(|e| bad(format!("{e}")))?;
    let (hlen, legacy) = if &head[..8] == MAGIC {
        f.read_exact(&mut head[8..]).map_err(|e| bad(format!("{e}")))?;
        (
            u64::from(u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"))),
            true,
        )
    } else {
        (u64::from_le_bytes(head[..8].try_into().expect("8 bytes")), false)
    };
    if hlen > MAX_HEADER {
        return Err(bad(format!("a header of {hlen} bytes")));
    }
    let mut body = Vec::new();
    f.take(hlen).read_to_end(&mut body).map_err(|e| bad(format!("{e}")))?;
    if body.len() as u64 != hlen {
        return Err(bad(format!("truncated header ({} of {hlen} bytes)", body.len())));
    }
    if legacy {
        return serde_json::from_slice(&body).map_err(|e| bad(format!("header: {e}")));
    }
    #[derive(Deserialize)]
    struct Outer {
        #[serde(rename = "__metadata__")]
        metadata: Option<std::collections::HashMap<String, String>>,
    }
    let outer: Outer = serde_json::from_slice(&body).map_err(|e| bad(format!("safetensors header: {e}")))?;
    header_of(outer.metadata.as_ref()).map_err(bad)
}

/// The number in a chunk's file name (`chunk-000012.safetensors` -> 12).
fn chunk_number(p: &Path) -> Option<u64> {
    p.file_stem()?.to_str()?.strip_prefix("chunk-")?.parse().ok()
}

/// The chunk files of a dataset directory (both formats), in order.
pub fn chunk_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::Io(format!("cannot read dataset directory {}: {e}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == EXT || e == LEGACY_EXT) && chunk_number(p).is_some())
        .collect();
    v.sort_by_key(|p| (chunk_number(p), p.clone()));
    Ok(v)
}

/// The path of the next chunk of `dir` (one past the highest present, of either format).
pub fn next_chunk_path(dir: &Path) -> Result<PathBuf> {
    let next = match std::fs::read_dir(dir) {
        Ok(_) => chunk_paths(dir)?
            .iter()
            .filter_map(|p| chunk_number(p))
            .max()
            .map_or(0, |m| m + 1),
        Err(_) => 0,
    };
    Ok(dir.join(format!("chunk-{next:06}.{EXT}")))
}

/// Rewrites every chunk of the first format (`.wmd`) in `dir` as a safetensors chunk of the
/// same number, then removes the old file; returns how many it rewrote. Each new chunk is
/// complete on disk before its old one goes, so an interrupted upgrade loses nothing (run
/// it again to finish).
pub fn upgrade(dir: &Path) -> Result<usize> {
    let mut done = 0;
    for old in chunk_paths(dir)?.into_iter().filter(|p| is_legacy(p)) {
        let (header, episodes) = read_chunk(&old)?;
        let new = old.with_extension(EXT);
        if new.exists() {
            // An upgrade stopped after writing it: it holds the same episodes if it reads.
            let (h, e) = read_chunk(&new)?;
            if h != header || e != episodes {
                return Err(Error::Io(format!(
                    "both {} and {} exist and differ: remove the one that is wrong",
                    old.display(),
                    new.display()
                )));
            }
        } else {
            write_chunk(&new, &header, &episodes)?;
        }
        std::fs::remove_file(&old).map_err(|e| Error::Io(format!("cannot remove {}: {e}", old.display())))?;
        done += 1;
    }
    Ok(done)
}

/// Samples sequences of `t` steps (`t + 1` observations) from `episodes`, as a batch in the
/// layout of [`crate::batch::sequences`]: `[B, T + 1, O...]`, `[B, T, A...]`, `[B, T]`,
/// `[B, T]`. Episodes shorter than `t` are skipped; `starts` picks `(episode, start step)`.
pub fn sequence_batch<E: std::borrow::Borrow<Episode>>(
    episodes: &[E],
    t: usize,
    starts: &[(usize, usize)],
) -> Result<crate::TensorDict> {
    use crate::batch::sequences;
    let mut obs = Vec::new();
    let mut acts = Vec::new();
    let mut rewards = Vec::new();
    let mut dones = Vec::new();
    for &(e, s) in starts {
        let ep: &Episode = episodes
            .get(e)
            .ok_or_else(|| Error::Shape(format!("no episode {e}")))?
            .borrow();
        if s + t > ep.len() {
            return Err(Error::Shape(format!(
                "sequence {s}..{} beyond episode of {} steps",
                s + t,
                ep.len()
            )));
        }
        let ov = ep.obs.view();
        let rows: Vec<_> = (s..=s + t).map(|k| ov.row(k)).collect::<Result<_>>()?;
        obs.push(Tensor::stack(&rows)?);
        let av = ep.actions.view();
        let rows: Vec<_> = (s..s + t).map(|k| av.row(k)).collect::<Result<_>>()?;
        acts.push(Tensor::stack(&rows)?);
        rewards.extend_from_slice(&ep.rewards[s..s + t]);
        dones.extend_from_slice(&ep.terminated[s..s + t]);
    }
    let b = starts.len();
    let st = |v: &[Tensor]| Tensor::stack(&v.iter().map(|x| x.view()).collect::<Vec<_>>());
    Ok(crate::TensorDict::new()
        .with(sequences::OBS, st(&obs)?)
        .with(sequences::ACTIONS, st(&acts)?)
        .with(sequences::REWARDS, Tensor::from_f32(&[b, t], rewards)?)
        .with(sequences::DONES, Tensor::from_u8(&[b, t], dones)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(n: usize, seed: u8) -> Episode {
        Episode {
            obs: Tensor::from_u8(
                &[n + 1, 2, 2, 1],
                (0..(n + 1) * 4).map(|i| (i as u8).wrapping_mul(seed)).collect(),
            )
            .unwrap(),
            actions: Tensor::from_f32(&[n, 3], (0..n * 3).map(|i| i as f32 * 0.5).collect()).unwrap(),
            rewards: (0..n).map(|i| i as f32 - 1.0).collect(),
            terminated: (0..n).map(|i| (i + 1 == n) as u8).collect(),
        }
    }

    fn header() -> ChunkHeader {
        ChunkHeader {
            observation_space: Space::uniform_box(&[2, 2, 1], DType::U8, 0.0, 255.0),
            action_space: Space::uniform_box(&[3], DType::F32, -10.0, 10.0),
            episode_lengths: vec![],
            env: "test".into(),
        }
    }

    #[test]
    fn chunks_round_trip_and_append() {
        let dir = tempfile::tempdir().unwrap();
        let eps = vec![episode(5, 3), episode(2, 7), episode(0, 1)];
        let p0 = next_chunk_path(dir.path()).unwrap();
        write_chunk(&p0, &header(), &eps).unwrap();
        let p1 = next_chunk_path(dir.path()).unwrap();
        assert!(p1.ends_with("chunk-000001.safetensors"), "{p1:?}");
        write_chunk(&p1, &header(), &eps[..1]).unwrap();
        let (h, back) = read_chunk(&p0).unwrap();
        assert_eq!(h.episode_lengths, vec![5, 2, 0]);
        assert_eq!(back, eps);
        assert_eq!(read_header(&p0).unwrap(), h);
        assert_eq!(chunk_paths(dir.path()).unwrap().len(), 2);
    }

    #[test]
    fn chunks_are_plain_safetensors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("chunk-000000.safetensors");
        write_chunk(&p, &header(), &[episode(5, 3), episode(2, 7)]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("observations").unwrap().shape(), &[9, 2, 2, 1]);
        assert_eq!(st.tensor("actions").unwrap().shape(), &[7, 3]);
        assert_eq!(st.tensor("actions").unwrap().dtype(), safetensors::Dtype::F32);
        assert_eq!(st.tensor("rewards").unwrap().shape(), &[7]);
        assert_eq!(st.tensor("terminated").unwrap().data(), &[0, 0, 0, 0, 1, 0, 1]);
        let lengths = st.tensor("episode_lengths").unwrap();
        assert_eq!(lengths.dtype(), safetensors::Dtype::I64);
        assert_eq!(lengths.data()[..8], 5i64.to_le_bytes());
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["format"], FORMAT);
    }

    /// A chunk in the first format, as wmrun wrote it before safetensors.
    fn legacy_bytes(header: &ChunkHeader, episodes: &[Episode]) -> Vec<u8> {
        let mut h = header.clone();
        h.episode_lengths = episodes.iter().map(|e| e.len()).collect();
        let json = serde_json::to_vec(&h).unwrap();
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        for e in episodes {
            out.extend(bytes_of(&e.obs));
            out.extend(bytes_of(&e.actions));
            out.extend(e.rewards.iter().flat_map(|r| r.to_le_bytes()));
            out.extend_from_slice(&e.terminated);
        }
        out
    }

    #[test]
    fn old_chunks_still_read_and_upgrade_in_place() {
        let dir = tempfile::tempdir().unwrap();
        let eps = vec![episode(4, 1), episode(3, 2)];
        std::fs::write(dir.path().join("chunk-000000.wmd"), legacy_bytes(&header(), &eps)).unwrap();
        std::fs::write(dir.path().join("chunk-000001.wmd"), legacy_bytes(&header(), &eps[..1])).unwrap();
        let old = chunk_paths(dir.path()).unwrap();
        assert_eq!(old.len(), 2);
        assert_eq!(read_chunk(&old[0]).unwrap().1, eps);
        assert_eq!(read_header(&old[1]).unwrap().episode_lengths, vec![4]);
        // New chunks go after the old ones, never over them.
        assert!(
            next_chunk_path(dir.path())
                .unwrap()
                .ends_with("chunk-000002.safetensors")
        );
        assert_eq!(upgrade(dir.path()).unwrap(), 2);
        let new = chunk_paths(dir.path()).unwrap();
        assert_eq!(
            new.iter()
                .map(|p| p.file_name().unwrap().to_str().unwrap())
                .collect::<Vec<_>>(),
            ["chunk-000000.safetensors", "chunk-000001.safetensors"]
        );
        assert_eq!(read_chunk(&new[0]).unwrap().1, eps);
        assert_eq!(upgrade(dir.path()).unwrap(), 0);
    }

    #[test]
    fn a_truncated_chunk_is_a_clear_error_and_others_survive() {
        let dir = tempfile::tempdir().unwrap();
        let p0 = next_chunk_path(dir.path()).unwrap();
        write_chunk(&p0, &header(), &[episode(4, 1)]).unwrap();
        let p1 = next_chunk_path(dir.path()).unwrap();
        write_chunk(&p1, &header(), &[episode(4, 2)]).unwrap();
        let bytes = std::fs::read(&p1).unwrap();
        std::fs::write(&p1, &bytes[..bytes.len() - 3]).unwrap();
        let e = read_chunk(&p1).unwrap_err().to_string();
        assert!(e.contains("chunk-000001.safetensors") && e.contains("truncated"), "{e}");
        assert!(read_chunk(&p0).is_ok());
        std::fs::write(&p1, b"garbage").unwrap();
        assert!(
            read_chunk(&p1)
                .unwrap_err()
                .to_string()
                .contains("not a valid dataset chunk")
        );
        let legacy = dir.path().join("chunk-000002.wmd");
        let old = legacy_bytes(&header(), &[episode(4, 2)]);
        std::fs::write(&legacy, &old[..old.len() - 1]).unwrap();
        assert!(read_chunk(&legacy).unwrap_err().to_string().contains("truncated"));
        std::fs::write(&legacy, b"garbage").unwrap();
        assert!(read_chunk(&legacy).unwrap_err().to_string().contains("WMRUNDS1"));
    }

    #[test]
    fn a_header_that_disagrees_with_the_arrays_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let good = chunk_bytes(&header(), &[episode(4, 1)]).unwrap();
        let (n, meta) = safetensors::SafeTensors::read_metadata(&good).unwrap();
        let st = safetensors::SafeTensors::deserialize(&good).unwrap();
        let mut h = header();
        // Absurd lengths: the sizes must be checked, not trusted.
        for lengths in [vec![5], vec![usize::MAX], vec![usize::MAX / 2, usize::MAX / 2]] {
            h.episode_lengths = lengths;
            let mut m = meta.metadata().clone().unwrap();
            m.insert("header".into(), serde_json::to_string(&h).unwrap());
            let arrays: Vec<(String, Raw)> = st
                .tensors()
                .into_iter()
                .map(|(name, t)| {
                    let raw = Raw {
                        dtype: t.dtype(),
                        shape: t.shape().to_vec(),
                        bytes: t.data().to_vec(),
                    };
                    (name, raw)
                })
                .collect();
            let bytes = safetensors::serialize(arrays.iter().map(|(k, r)| (k.as_str(), r)), Some(m)).unwrap();
            let p = dir.path().join("chunk-000000.safetensors");
            std::fs::write(&p, bytes).unwrap();
            let e = read_chunk(&p).unwrap_err().to_string();
            assert!(
                e.contains("chunk-000000.safetensors") && (e.contains("header") || e.contains("overflow")),
                "{e}"
            );
        }
        assert!(n > 0);
    }

    /// Corrupted chunks of both formats (random bytes flipped, cut short, a header rewritten
    /// with random lengths) are errors, never panics or huge allocations: 4,000 cases.
    #[test]
    fn corrupted_chunks_never_panic() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let dir = tempfile::tempdir().unwrap();
        let eps = vec![episode(5, 3), episode(2, 7)];
        let valid = [chunk_bytes(&header(), &eps).unwrap(), legacy_bytes(&header(), &eps)];
        let (mut cases, mut refused) = (0, 0);
        for i in 0..4_000 {
            let mut b = valid[i % 2].clone();
            match rng.random_range(0..3) {
                0 => {
                    for _ in 0..rng.random_range(1..6) {
                        let k = rng.random_range(0..b.len());
                        b[k] = rng.random();
                    }
                }
                1 => b.truncate(rng.random_range(0..b.len())),
                _ => {
                    // Valid framing around a header that lies about the episode lengths.
                    let mut h = header();
                    h.episode_lengths = (0..rng.random_range(0..4))
                        .map(|_| {
                            if rng.random() {
                                rng.random::<u64>() as usize
                            } else {
                                rng.random_range(0..10)
                            }
                        })
                        .collect();
                    let json = serde_json::to_string(&h).unwrap();
                    if i % 2 == 0 {
                        let st = safetensors::SafeTensors::deserialize(&valid[0]).unwrap();
                        let arrays: Vec<(String, Raw)> = st
                            .tensors()
                            .into_iter()
                            .map(|(n, t)| {
                                (
                                    n,
                                    Raw {
                                        dtype: t.dtype(),
                                        shape: t.shape().to_vec(),
                                        bytes: t.data().to_vec(),
                                    },
                                )
                            })
                            .collect();
                        let meta = std::collections::HashMap::from([
                            ("format".to_string(), FORMAT.to_string()),
                            ("header".to_string(), json),
                        ]);
                        b = safetensors::serialize(arrays.iter().map(|(k, r)| (k.as_str(), r)), Some(meta)).unwrap();
                    } else {
                        b = MAGIC.to_vec();
                        b.extend_from_slice(&(json.len() as u32).to_le_bytes());
                        b.extend_from_slice(json.as_bytes());
                        b.extend(std::iter::repeat_n(0u8, rng.random_range(0..200)));
                    }
                }
            }
            let ext = if i % 2 == 0 { "safetensors" } else { "wmd" };
            let p = dir.path().join(format!("chunk-000000.{ext}"));
            std::fs::write(&p, &b).unwrap();
            cases += 1;
            refused += usize::from(read_chunk(&p).is_err());
            let _ = read_header(&p);
        }
        eprintln!("corrupted chunks: {cases} cases, {refused} refused, none panicked");
        assert!(refused > cases / 2, "{refused} of {cases}");
    }

    #[test]
    fn sequences_have_the_documented_layout() {
        let eps = vec![episode(5, 3)];
        let b = sequence_batch(&eps, 3, &[(0, 0), (0, 2)]).unwrap();
        assert_eq!(b.get("obs").unwrap().shape(), &[2, 4, 2, 2, 1]);
        assert_eq!(b.get("actions").unwrap().shape(), &[2, 3, 3]);
        assert_eq!(b.get("dones").unwrap().as_u8().unwrap(), &[0, 0, 0, 0, 0, 1]);
        assert!(sequence_batch(&eps, 3, &[(0, 3)]).is_err());
    }
}
