//! The model file: a versioned little-endian binary with a checksum, written atomically.
//!
//! Layout: magic `PPFMEAM\x1a` (8 bytes) | format version u32 | payload length u64 |
//! CRC-32 of the payload u32 | payload. The payload holds the library version, units, build
//! parameters, the sampled points with directions, each view's camera direction and points
//! (compressed rows), and the hash table with each entry's pair orientation.

use crate::error::{CoreError, Result};
use crate::features::FeatureKind;
use crate::geometry::Vec3;
use crate::model::{HashTable, ModelParams, PpfModel};
use std::io::Write;
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"PPFMEAM\x1a";
/// Format version written by this library; files with a larger version are refused.
pub const FORMAT_VERSION: u32 = 2;
const HEADER_LEN: usize = 8 + 4 + 8 + 4;

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn u32s(&mut self, v: &[u32]) {
        self.u64(v.len() as u64);
        v.iter().for_each(|&x| self.u32(x));
    }
    fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        v.iter().for_each(|&x| self.f32(x));
    }
    fn i8s(&mut self, v: &[i8]) {
        self.u64(v.len() as u64);
        v.iter().for_each(|&x| self.u8(x as u8));
    }
    fn vec3s(&mut self, v: &[Vec3]) {
        self.u64(v.len() as u64);
        v.iter().flatten().for_each(|&x| self.f32(x));
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        if self.buf.len() - self.pos < n {
            return Err("ends before its contents do (damaged)".into());
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> std::result::Result<u32, String> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f32(&mut self) -> std::result::Result<f32, String> {
        Ok(f32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn str(&mut self) -> std::result::Result<String, String> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec())
            .map_err(|_| "holds a string that is not UTF-8 (damaged)".to_string())
    }
    /// Length prefix of an array of `elem` bytes each, checked against what is left before
    /// anything is allocated.
    fn count(&mut self, elem: usize) -> std::result::Result<usize, String> {
        let n = self.u64()?;
        let left = (self.buf.len() - self.pos) as u64;
        if n.checked_mul(elem as u64).is_none_or(|b| b > left) {
            return Err("declares more data than it holds (damaged)".into());
        }
        Ok(n as usize)
    }
    fn u32s(&mut self) -> std::result::Result<Vec<u32>, String> {
        let n = self.count(4)?;
        (0..n).map(|_| self.u32()).collect()
    }
    fn f32s(&mut self) -> std::result::Result<Vec<f32>, String> {
        let n = self.count(4)?;
        (0..n).map(|_| self.f32()).collect()
    }
    fn i8s(&mut self) -> std::result::Result<Vec<i8>, String> {
        let n = self.count(1)?;
        Ok(self.take(n)?.iter().map(|&b| b as i8).collect())
    }
    fn vec3s(&mut self) -> std::result::Result<Vec<Vec3>, String> {
        let n = self.count(12)?;
        (0..n)
            .map(|_| Ok([self.f32()?, self.f32()?, self.f32()?]))
            .collect()
    }
}

/// Serialises a model to bytes (header + payload).
pub fn to_bytes(model: &PpfModel, library_version: &str) -> Vec<u8> {
    let mut w = Writer(Vec::new());
    w.str(library_version);
    w.str(&model.units);
    let p = &model.params;
    w.u8(p.kind.code());
    w.f32(p.tau_d);
    w.f32(p.d_angle);
    w.f32(p.sampling_fraction);
    w.u8(p.diameter.is_some() as u8);
    w.f32(p.diameter.unwrap_or(0.0));
    w.f32(model.diameter);
    w.vec3s(&model.points);
    w.vec3s(&model.directions);
    w.vec3s(&model.view_directions);
    let mut starts = vec![0u32];
    for v in &model.views {
        starts.push(starts.last().expect("non-empty") + v.len() as u32);
    }
    w.u32s(&starts);
    w.u32s(&model.views.concat());
    w.u32s(&model.table.keys);
    w.u32s(&model.table.starts);
    w.u32s(&model.table.entry_ref);
    w.f32s(&model.table.entry_alpha);
    w.i8s(&model.table.entry_cos);
    let payload = w.0;
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// What a model file says about itself besides the model.
#[derive(Clone, Debug)]
pub struct FileInfo {
    pub format_version: u32,
    pub library_version: String,
}

/// Parses bytes written by [`to_bytes`]; every kind of damage is an error message.
pub fn from_bytes(bytes: &[u8]) -> std::result::Result<(PpfModel, FileInfo), String> {
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err("is not a ppf-meam model file (wrong magic number)".into());
    }
    if bytes.len() < HEADER_LEN {
        return Err(format!(
            "is truncated: {} bytes, shorter than the {HEADER_LEN}-byte header",
            bytes.len()
        ));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version > FORMAT_VERSION {
        return Err(format!("was written in model format {version} by a newer ppf-meam; this version reads format {FORMAT_VERSION} and older: upgrade ppf-meam or rebuild the model"));
    }
    if version == 0 {
        return Err("declares model format 0, which does not exist (damaged)".into());
    }
    if version < FORMAT_VERSION {
        return Err(format!("was written in model format {version}, whose hash table lacks the pair orientations this version votes with (format {FORMAT_VERSION}): rebuild the model from its mesh"));
    }
    let declared = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    let actual = (bytes.len() - HEADER_LEN) as u64;
    if declared != actual {
        return Err(if actual < declared {
            format!("is truncated: header declares {declared} payload bytes, file holds {actual}")
        } else {
            format!(
                "has {} unexpected trailing bytes (damaged)",
                actual - declared
            )
        });
    }
    let crc = u32::from_le_bytes(bytes[20..24].try_into().expect("4 bytes"));
    let payload = &bytes[HEADER_LEN..];
    if crc32fast::hash(payload) != crc {
        return Err("is corrupted: its checksum does not match its contents".into());
    }
    let mut r = Reader {
        buf: payload,
        pos: 0,
    };
    let library_version = r.str()?;
    let units = r.str()?;
    let kind = FeatureKind::from_code(r.u8()?).ok_or("names an unknown feature kind (damaged)")?;
    let tau_d = r.f32()?;
    let d_angle = r.f32()?;
    let sampling_fraction = r.f32()?;
    let has_d = r.u8()? != 0;
    let given_d = r.f32()?;
    let diameter = r.f32()?;
    let params = ModelParams {
        kind,
        tau_d,
        d_angle,
        sampling_fraction,
        diameter: has_d.then_some(given_d),
    };
    params
        .validate()
        .map_err(|e| format!("holds invalid build parameters: {e}"))?;
    if !(diameter.is_finite() && diameter > 0.0) {
        return Err("holds an invalid diameter (damaged)".into());
    }
    let points = r.vec3s()?;
    let directions = r.vec3s()?;
    let view_directions = r.vec3s()?;
    let view_starts = r.u32s()?;
    let view_members = r.u32s()?;
    if directions.len() != points.len() || points.is_empty() {
        return Err("holds point arrays of different lengths (damaged)".into());
    }
    if view_directions.is_empty()
        || view_starts.len() != view_directions.len() + 1
        || view_starts[0] != 0
        || view_starts.windows(2).any(|w| w[0] > w[1])
        || *view_starts.last().expect("non-empty") as usize != view_members.len()
    {
        return Err("holds views that do not match their directions (damaged)".into());
    }
    let views: Vec<Vec<u32>> = view_starts
        .windows(2)
        .map(|w| view_members[w[0] as usize..w[1] as usize].to_vec())
        .collect();
    if views.iter().any(|v| v.is_empty()) {
        return Err("holds a view without points (damaged)".into());
    }
    let unit = |u: &Vec3| (u[0] * u[0] + u[1] * u[1] + u[2] * u[2] - 1.0).abs() < 1e-3;
    let unnamed_single_view = views.len() == 1 && view_directions[0] == [0.0; 3];
    if !(unnamed_single_view || view_directions.iter().all(unit)) {
        return Err("holds a view direction that is not a unit vector (damaged)".into());
    }
    if views.iter().any(|v| {
        v.windows(2).any(|w| w[0] >= w[1]) || v.last().is_some_and(|&i| i as usize >= points.len())
    }) {
        return Err(
            "refers to a point that does not exist or lists one twice in a view (damaged)".into(),
        );
    }
    let keys = r.u32s()?;
    let starts = r.u32s()?;
    let entry_ref = r.u32s()?;
    let entry_alpha = r.f32s()?;
    let entry_cos = r.i8s()?;
    if r.pos != payload.len() {
        return Err("holds data after the model (damaged)".into());
    }
    let table = HashTable::from_parts(
        keys,
        starts,
        entry_ref,
        entry_alpha,
        entry_cos,
        points.len(),
    )
    .map_err(|e| format!("{e} (damaged)"))?;
    let model = PpfModel::from_parts(
        params,
        diameter,
        units,
        points,
        directions,
        views,
        view_directions,
        table,
    );
    Ok((
        model,
        FileInfo {
            format_version: version,
            library_version,
        },
    ))
}

/// Writes the model atomically: a temporary file beside `path`, flushed to disk, then renamed.
pub fn save(model: &PpfModel, path: &Path, library_version: &str) -> Result<()> {
    let io = |e: std::io::Error| CoreError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let bytes = to_bytes(model, library_version);
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().ok_or_else(|| CoreError::ModelFile {
        path: path.display().to_string(),
        message: "is not a file path".into(),
    })?;
    // The process and a per-save number: two threads saving one path write two temporary files.
    static SAVES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let tmp = dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        SAVES.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// Reads a model file; a damaged, foreign or newer file is a [`CoreError::ModelFile`].
pub fn load(path: &Path) -> Result<(PpfModel, FileInfo)> {
    let bytes = std::fs::read(path).map_err(|e| CoreError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    from_bytes(&bytes).map_err(|message| CoreError::ModelFile {
        path: path.display().to_string(),
        message,
    })
}
