//! Rollout datasets on disk: a directory of chunk files, each holding whole episodes
//! (observations, actions, rewards, terminations), written atomically so a crash never
//! leaves a half-written chunk, and appended to by writing more chunks.
//!
//! A chunk file `chunk-NNNNNN.wmd` is: the 8 bytes `WMRUNDS1`, a little-endian `u32` header
//! length, a JSON header ([`ChunkHeader`]), then per episode its raw little-endian arrays in
//! this order: observations `[len + 1, O...]` (the last is the final observation),
//! actions `[len, A...]`, rewards `f32 [len]`, terminated `u8 [len]`. A reader checks the
//! total size against the header, so a truncated or corrupt chunk is an error naming the file,
//! and the other chunks stay usable.

use crate::space::Space;
use crate::tensor::{DType, Data, Tensor};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"WMRUNDS1";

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

fn chunk_bytes(header: &ChunkHeader, episodes: &[Episode]) -> Result<Vec<u8>> {
    let mut h = header.clone();
    h.episode_lengths = episodes.iter().map(|e| e.len()).collect();
    let json = serde_json::to_vec(&h)?;
    let mut out = Vec::with_capacity(16 + json.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    for e in episodes {
        let n = e.len();
        if e.obs.shape() != with_lead(n + 1, &h.observation_space).as_slice()
            || e.actions.shape() != with_lead(n, &h.action_space).as_slice()
            || e.terminated.len() != n
        {
            return Err(Error::Shape(format!(
                "episode of {n} steps with observations {:?} and actions {:?}",
                e.obs.shape(),
                e.actions.shape()
            )));
        }
        out.extend(bytes_of(&e.obs));
        out.extend(bytes_of(&e.actions));
        out.extend(e.rewards.iter().flat_map(|r| r.to_le_bytes()));
        out.extend_from_slice(&e.terminated);
    }
    Ok(out)
}

/// Reads a chunk file, checking its size against its header.
pub fn read_chunk(path: &Path) -> Result<(ChunkHeader, Vec<Episode>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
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
    let expected: usize = 12
        + hlen
        + header
            .episode_lengths
            .iter()
            .map(|&n| (n + 1) * osz + n * asz + n * 5)
            .sum::<usize>();
    if bytes.len() != expected {
        return Err(bad(format!(
            "{} bytes but its header describes {expected} (truncated or corrupt; the other chunks are unaffected)",
            bytes.len()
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

/// Reads only the header of a chunk file (its episode lengths, spaces and env).
pub fn read_header(path: &Path) -> Result<ChunkHeader> {
    use std::io::Read;
    let bad = |why: String| Error::Io(format!("{} is not a valid dataset chunk: {why}", path.display()));
    let mut f = std::fs::File::open(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let mut head = [0u8; 12];
    f.read_exact(&mut head).map_err(|e| bad(format!("{e}")))?;
    if &head[..8] != MAGIC {
        return Err(bad("it does not start with WMRUNDS1".into()));
    }
    let hlen = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes")) as usize;
    let mut body = Vec::new();
    f.take(hlen as u64)
        .read_to_end(&mut body)
        .map_err(|e| bad(format!("{e}")))?;
    if body.len() != hlen {
        return Err(bad(format!("truncated header ({} of {hlen} bytes)", body.len())));
    }
    serde_json::from_slice(&body).map_err(|e| bad(format!("header: {e}")))
}

/// The chunk files of a dataset directory, in order.
pub fn chunk_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::Io(format!("cannot read dataset directory {}: {e}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("chunk-") && n.ends_with(".wmd"))
        })
        .collect();
    v.sort();
    Ok(v)
}

/// The path of the next chunk of `dir` (one past the highest present).
pub fn next_chunk_path(dir: &Path) -> Result<PathBuf> {
    let next = match std::fs::read_dir(dir) {
        Ok(_) => chunk_paths(dir)?
            .iter()
            .filter_map(|p| p.file_stem()?.to_str()?.strip_prefix("chunk-")?.parse::<u64>().ok())
            .max()
            .map_or(0, |m| m + 1),
        Err(_) => 0,
    };
    Ok(dir.join(format!("chunk-{next:06}.wmd")))
}

/// Samples sequences of `t` steps (`t + 1` observations) from `episodes`, as a batch in the
/// layout of [`crate::batch::sequences`]: `[B, T + 1, O...]`, `[B, T, A...]`, `[B, T]`,
/// `[B, T]`. Episodes shorter than `t` are skipped; `starts` picks `(episode, start step)`.
pub fn sequence_batch(episodes: &[Episode], t: usize, starts: &[(usize, usize)]) -> Result<crate::TensorDict> {
    use crate::batch::sequences;
    let mut obs = Vec::new();
    let mut acts = Vec::new();
    let mut rewards = Vec::new();
    let mut dones = Vec::new();
    for &(e, s) in starts {
        let ep = episodes.get(e).ok_or_else(|| Error::Shape(format!("no episode {e}")))?;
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
        let eps = vec![episode(5, 3), episode(2, 7)];
        let p0 = next_chunk_path(dir.path()).unwrap();
        write_chunk(&p0, &header(), &eps).unwrap();
        let p1 = next_chunk_path(dir.path()).unwrap();
        assert!(p1.ends_with("chunk-000001.wmd"), "{p1:?}");
        write_chunk(&p1, &header(), &eps[..1]).unwrap();
        let (h, back) = read_chunk(&p0).unwrap();
        assert_eq!(h.episode_lengths, vec![5, 2]);
        assert_eq!(back, eps);
        assert_eq!(chunk_paths(dir.path()).unwrap().len(), 2);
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
        assert!(e.contains("chunk-000001.wmd") && e.contains("truncated"), "{e}");
        assert!(read_chunk(&p0).is_ok());
        std::fs::write(&p1, b"garbage").unwrap();
        assert!(read_chunk(&p1).unwrap_err().to_string().contains("WMRUNDS1"));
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
