//! The tile-set format (`maptiles/<name>/`), little-endian and fixed-width so that the
//! reader casts memory-mapped bytes without copying:
//!
//! ```text
//! manifest.toml   format, version, voxel size, bounds, counts, per-file sizes and CRC-32s, source
//! voxels.bin      32-byte header (b"GSRVOX\0\0", version, count, voxel size, record size),
//!                 then VoxelRecord x count, sorted by key
//! gaussians.bin   32-byte header (b"GSRGAU\0\0", version, count, record size),
//!                 then Gaussian (56 bytes) x count, grouped by voxel
//! road.bin        optional: 32-byte header (b"GSRROAD\0", version, cells, columns, rows),
//!                 then the road's height (f32, NaN where none) x cells, row-major in y;
//!                 the grid's origin and cell size are in the manifest's [road]
//! ```
//! Opening checks the manifest, the voxel table (size and CRC) and the Gaussian file's header
//! and size, and reads no Gaussian: each voxel's range carries its own CRC, checked when the
//! range is taken. `verify_all` reads everything. Writing goes to a temporary folder whose
//! files are synced before it is renamed into place, so a crash never leaves a half map under
//! the real name.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::grid::{VoxelGrid, VoxelKey};
use super::road::RoadGrid;
use crate::splat::gaussian::GAUSSIAN_BYTES;
use crate::splat::Gaussian;

pub const FORMAT: &str = "gsreloc-tiles";
pub const VERSION: u32 = 1;
const VOXEL_MAGIC: &[u8; 8] = b"GSRVOX\0\0";
const GAUSS_MAGIC: &[u8; 8] = b"GSRGAU\0\0";
const ROAD_MAGIC: &[u8; 8] = b"GSRROAD\0";
const ROAD_FILE: &str = "road.bin";
const HEADER: usize = 32;

/// One voxel of the table. 32 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct VoxelRecord {
    /// `VoxelKey::hash`: sorts like (ix, iy).
    pub key: u64,
    pub centre: [f32; 2],
    /// First Gaussian of the voxel in gaussians.bin, and how many.
    pub first: u32,
    pub count: u32,
    /// CRC-32 of the voxel's Gaussian records.
    pub crc32: u32,
    pub pad: u32,
}

const _: () = assert!(std::mem::size_of::<VoxelRecord>() == 32);

#[derive(Debug, thiserror::Error)]
pub enum TileSetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: checksum mismatch ({what}: expected {expected:08x}, found {found:08x}); the file is corrupted")]
    Checksum {
        path: String,
        what: String,
        expected: u32,
        found: u32,
    },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> TileSetError {
    TileSetError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn format_err(path: &Path, message: impl Into<String>) -> TileSetError {
    TileSetError::Format {
        path: path.display().to_string(),
        message: message.into(),
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub bytes: u64,
    pub crc32: u32,
}

/// Where the map came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Source {
    pub dataset: String,
    pub sequence: String,
    pub frames: String,
    /// The camera of the drive (query images must match it).
    #[serde(default)]
    pub camera: Option<crate::geom::PinholeCamera>,
    /// The colour behind every Gaussian: the mean sky of the drive (renders are composited
    /// on it so that they compare with real images, sky included).
    #[serde(default)]
    pub background: Option<[f32; 3]>,
}

/// The sequence name `gsreloc-pack --rgbd` records: a hand-held RGB-D camera, not a car.
pub const HANDHELD_SEQUENCE: &str = "rgbd";

impl Source {
    /// Whether the map was built from a hand-held camera, which moves in all six degrees of
    /// freedom (a car's camera moves in x, y and the road's yaw).
    pub fn is_handheld(&self) -> bool {
        self.sequence == HANDHELD_SEQUENCE
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub voxel_size: f64,
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    pub voxels: u64,
    pub gaussians: u64,
    pub voxel_file: FileEntry,
    pub gaussian_file: FileEntry,
    pub source: Source,
    /// The road's height grid, when the map has one (maps baked before it have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road: Option<RoadEntry>,
}

/// Where `road.bin` is and the grid it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadEntry {
    pub file: FileEntry,
    /// World x, y of the first cell's corner, metres.
    pub origin: [f64; 2],
    pub cell: f64,
    pub columns: u32,
    pub rows: u32,
}

fn header(magic: &[u8; 8], count: u32, a: u32, b: u32) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(magic);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&count.to_le_bytes());
    h[16..20].copy_from_slice(&a.to_le_bytes());
    h[20..24].copy_from_slice(&b.to_le_bytes());
    h
}

fn write_synced(path: &Path, parts: &[&[u8]]) -> Result<(u64, u32), TileSetError> {
    let mut f = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    let mut crc = crc32fast::Hasher::new();
    let mut bytes = 0u64;
    for p in parts {
        f.write_all(p).map_err(|e| io_err(path, e))?;
        crc.update(p);
        bytes += p.len() as u64;
    }
    f.sync_all().map_err(|e| io_err(path, e))?;
    Ok((bytes, crc.finalize()))
}

/// Writes `gaussians` as a tile set at `dir`, replacing what was there only once the new set
/// is complete on disk.
pub fn write_tileset(
    dir: &Path,
    gaussians: &[Gaussian],
    voxel_size: f64,
    source: Source,
) -> Result<Manifest, TileSetError> {
    stage_tileset(dir, gaussians, voxel_size, source)?.commit()
}

/// A tile set written in full to a hidden folder beside its destination, not yet in place:
/// what else belongs to it (its road, its signature) is added to [`Staged::path`] before
/// [`Staged::commit`] puts it all in place in one rename. Dropped uncommitted (an error on
/// the way), the folder is removed and the destination is as it was.
pub struct Staged {
    tmp: PathBuf,
    dir: PathBuf,
    name: String,
    committed: bool,
}

impl Staged {
    /// A staged copy of the set at `dir`, to add a file to before it replaces the set: its
    /// files hard-linked (copied where links cannot be made). Every writer here writes a new
    /// file and renames it, so nothing written to the copy reaches the set in place.
    pub fn copy_of(dir: &Path) -> Result<Staged, TileSetError> {
        let staged = Staged::empty_beside(dir)?;
        for e in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
            let e = e.map_err(|e| io_err(dir, e))?;
            let to = staged.tmp.join(e.file_name());
            if std::fs::hard_link(e.path(), &to).is_err() {
                std::fs::copy(e.path(), &to).map_err(|err| io_err(&e.path(), err))?;
            }
        }
        Ok(staged)
    }

    /// A new hidden folder beside `dir` (`.NAME.tmp-PID`), after removing those that killed
    /// bakes left.
    fn empty_beside(dir: &Path) -> Result<Staged, TileSetError> {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "tiles".into());
        let tmp = dir.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
        let parent = tmp.parent().filter(|p| !p.as_os_str().is_empty());
        remove_stale_stages(parent.unwrap_or(Path::new(".")), &name);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
        // From here an error removes the folder (the drop).
        Ok(Staged {
            tmp,
            dir: dir.to_path_buf(),
            name,
            committed: false,
        })
    }

    /// The staged set's folder, to add files to.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Puts the staged set in place of the destination (atomically where the file system
    /// can exchange two folders), and returns its manifest as it is now.
    pub fn commit(mut self) -> Result<Manifest, TileSetError> {
        let manifest = read_manifest(&self.tmp.join("manifest.toml"))?;
        if let Ok(d) = std::fs::File::open(&self.tmp) {
            let _ = d.sync_all();
        }
        swap_in(&self.tmp, &self.dir, &self.name)?;
        self.committed = true;
        Ok(manifest)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// The hidden folders that bakes of `name` killed before they finished left beside it
/// (`.NAME.tmp-PID` of a process that is gone): removed, as no one will finish them. A
/// `.NAME.old-PID` (the fallback swap killed between its two renames) is left alone: it may
/// be the only copy of the map.
fn remove_stale_stages(parent: &Path, name: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    let prefix = format!(".{name}.tmp-");
    let pid_of = |n: &str| n.strip_prefix(&prefix).and_then(|p| p.parse::<i32>().ok());
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(pid_of) else {
            continue;
        };
        // SAFETY: kill(2) with signal 0 sends nothing; it only asks whether `pid` exists.
        let gone = unsafe { libc::kill(pid, 0) } != 0
            && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
        if gone {
            tracing::info!(
                "removing {}, left by a bake that was killed",
                e.path().display()
            );
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Writes `gaussians` as a tile set into a hidden folder beside `dir` (see [`Staged`]).
pub fn stage_tileset(
    dir: &Path,
    gaussians: &[Gaussian],
    voxel_size: f64,
    source: Source,
) -> Result<Staged, TileSetError> {
    if !voxel_size.is_finite() || voxel_size <= 0.0 {
        return Err(format_err(
            dir,
            format!("voxel size {voxel_size}: expected a positive size"),
        ));
    }
    if gaussians.len() > u32::MAX as usize {
        return Err(format_err(dir, "more than 2^32 Gaussians"));
    }
    // Group by voxel, keys in order, Gaussians in their original order within a voxel.
    let mut order: Vec<(u64, usize)> = gaussians
        .iter()
        .enumerate()
        .map(|(i, g)| {
            (
                VoxelKey::of(g.mean[0] as f64, g.mean[1] as f64, voxel_size).hash(),
                i,
            )
        })
        .collect();
    order.sort();
    let sorted: Vec<Gaussian> = order.iter().map(|&(_, i)| gaussians[i]).collect();
    let mut records: Vec<VoxelRecord> = Vec::new();
    for (pos, &(key, _)) in order.iter().enumerate() {
        match records.last_mut() {
            Some(r) if r.key == key => r.count += 1,
            _ => {
                let c = VoxelKey::from_hash(key).centre(voxel_size);
                records.push(VoxelRecord {
                    key,
                    centre: [c[0] as f32, c[1] as f32],
                    first: pos as u32,
                    count: 1,
                    crc32: 0,
                    pad: 0,
                });
            }
        }
    }
    for r in &mut records {
        let range = &sorted[r.first as usize..(r.first + r.count) as usize];
        r.crc32 = crc32fast::hash(bytemuck::cast_slice(range));
    }
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for g in gaussians {
        for k in 0..3 {
            lo[k] = lo[k].min(g.mean[k] as f64);
            hi[k] = hi[k].max(g.mean[k] as f64);
        }
    }
    if gaussians.is_empty() {
        (lo, hi) = ([0.0; 3], [0.0; 3]);
    }
    let staged = Staged::empty_beside(dir)?;
    let tmp = staged.tmp.clone();
    let vh = header(
        VOXEL_MAGIC,
        records.len() as u32,
        (voxel_size as f32).to_bits(),
        32,
    );
    let (vbytes, vcrc) = write_synced(
        &tmp.join("voxels.bin"),
        &[&vh, bytemuck::cast_slice(&records)],
    )?;
    let gh = header(GAUSS_MAGIC, sorted.len() as u32, GAUSSIAN_BYTES as u32, 0);
    let (gbytes, gcrc) = write_synced(
        &tmp.join("gaussians.bin"),
        &[&gh, bytemuck::cast_slice(&sorted)],
    )?;
    let manifest = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        voxel_size,
        bounds_min: lo,
        bounds_max: hi,
        voxels: records.len() as u64,
        gaussians: sorted.len() as u64,
        voxel_file: FileEntry {
            name: "voxels.bin".into(),
            bytes: vbytes,
            crc32: vcrc,
        },
        gaussian_file: FileEntry {
            name: "gaussians.bin".into(),
            bytes: gbytes,
            crc32: gcrc,
        },
        source,
        road: None,
    };
    let text = toml::to_string_pretty(&manifest).map_err(|e| format_err(&tmp, e.to_string()))?;
    write_synced(&tmp.join("manifest.toml"), &[text.as_bytes()])?;
    Ok(staged)
}

/// Puts the complete set at `tmp` in place of `dir`. Where an old set is there, the two are
/// exchanged in one atomic rename (Linux's RENAME_EXCHANGE), so a process killed at any
/// instant leaves the old set or the new one at `dir`, never neither; the old set, now at
/// `tmp`, is removed last. Where the file system cannot exchange, the old set moves aside
/// first (a kill between the two renames leaves it there, named `.NAME.old-PID`).
fn swap_in(tmp: &Path, dir: &Path, name: &str) -> Result<(), TileSetError> {
    if !dir.exists() {
        return std::fs::rename(tmp, dir).map_err(|e| io_err(dir, e));
    }
    match exchange(tmp, dir) {
        Ok(()) => {
            let _ = std::fs::remove_dir_all(tmp);
            Ok(())
        }
        Err(e) if matches!(e.raw_os_error(), Some(libc::EINVAL | libc::ENOSYS)) => {
            let old = dir.with_file_name(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(dir, &old).map_err(|e| io_err(dir, e))?;
            std::fs::rename(tmp, dir).map_err(|e| io_err(dir, e))?;
            let _ = std::fs::remove_dir_all(&old);
            Ok(())
        }
        Err(e) => Err(io_err(dir, e)),
    }
}

/// Exchanges two paths atomically (renameat2 with RENAME_EXCHANGE).
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))
    };
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: both are NUL-terminated paths that live across the call; AT_FDCWD resolves
    // them relative to the working directory, as std's rename does.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    match rc {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// Adds `road` to the tile set at `dir` (replacing any road it had): `road.bin` is synced
/// first and the manifest naming it replaced by rename, so a crash leaves the map as it was
/// or with its road, never a manifest naming a half-written file.
pub fn write_road(dir: &Path, road: &RoadGrid) -> Result<Manifest, TileSetError> {
    let mpath = dir.join("manifest.toml");
    let mut manifest = read_manifest(&mpath)?;
    let (origin, cell, nx, ny, z) = road.parts();
    let too_big = || format_err(dir, format!("a road grid of {nx} x {ny} cells is too big"));
    let cells = u32::try_from(z.len()).map_err(|_| too_big())?;
    let (columns, rows) = (
        u32::try_from(nx).map_err(|_| too_big())?,
        u32::try_from(ny).map_err(|_| too_big())?,
    );
    let tmp_road = dir.join(format!(".{ROAD_FILE}.tmp-{}", std::process::id()));
    let h = header(ROAD_MAGIC, cells, columns, rows);
    let (bytes, crc32) = write_synced(&tmp_road, &[&h, bytemuck::cast_slice(z)])?;
    let road_path = dir.join(ROAD_FILE);
    std::fs::rename(&tmp_road, &road_path).map_err(|e| io_err(&road_path, e))?;
    manifest.road = Some(RoadEntry {
        file: FileEntry {
            name: ROAD_FILE.into(),
            bytes,
            crc32,
        },
        origin,
        cell,
        columns,
        rows,
    });
    let text = toml::to_string_pretty(&manifest).map_err(|e| format_err(&mpath, e.to_string()))?;
    let tmp_manifest = dir.join(format!(".manifest.toml.tmp-{}", std::process::id()));
    write_synced(&tmp_manifest, &[text.as_bytes()])?;
    std::fs::rename(&tmp_manifest, &mpath).map_err(|e| io_err(&mpath, e))?;
    Ok(manifest)
}

fn read_manifest(mpath: &Path) -> Result<Manifest, TileSetError> {
    let text = std::fs::read_to_string(mpath).map_err(|e| io_err(mpath, e))?;
    let manifest: Manifest = toml::from_str(&text).map_err(|e| format_err(mpath, e.to_string()))?;
    if manifest.format != FORMAT || manifest.version != VERSION {
        return Err(format_err(
            mpath,
            format!(
                "{} version {}, this build reads {FORMAT} version {VERSION}",
                manifest.format, manifest.version
            ),
        ));
    }
    Ok(manifest)
}

/// A whole file's bytes against the CRC-32 its manifest records.
fn check_whole_file(path: &Path, bytes: &[u8], expected: u32) -> Result<(), TileSetError> {
    let found = crc32fast::hash(bytes);
    if found != expected {
        return Err(TileSetError::Checksum {
            path: path.display().to_string(),
            what: "whole file".into(),
            expected,
            found,
        });
    }
    Ok(())
}

/// The road grid the manifest names, checked against its header, size and CRC.
fn read_road(dir: &Path, entry: &RoadEntry) -> Result<RoadGrid, TileSetError> {
    let path = dir.join(&entry.file.name);
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let cells = entry.columns as u64 * entry.rows as u64;
    check_header(&path, &bytes, ROAD_MAGIC, 4, cells)?;
    let word = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    if (word(16), word(20)) != (entry.columns, entry.rows) {
        return Err(format_err(
            &path,
            format!(
                "a grid of {} x {} cells, the manifest says {} x {}",
                word(16),
                word(20),
                entry.columns,
                entry.rows
            ),
        ));
    }
    check_whole_file(&path, &bytes, entry.file.crc32)?;
    let z: Vec<f32> = bytes[HEADER..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    RoadGrid::from_parts(
        entry.origin,
        entry.cell,
        entry.columns as usize,
        entry.rows as usize,
        z,
    )
    .ok_or_else(|| {
        format_err(
            &dir.join("manifest.toml"),
            format!(
                "[road]: origin {:?} and cell {} m: expected finite values and a positive cell",
                entry.origin, entry.cell
            ),
        )
    })
}

/// An open tile set: the manifest, the mapped voxel table and Gaussian file, the KD-tree.
pub struct TileSet {
    pub dir: PathBuf,
    pub manifest: Manifest,
    voxels: memmap2::Mmap,
    gaussians: memmap2::Mmap,
    /// The Gaussian file as opened: a read past the end of a mapping of a file truncated
    /// since is SIGBUS, so each gather first checks the file still holds what is mapped.
    gaussian_handle: std::fs::File,
    grid: VoxelGrid,
    road: Option<RoadGrid>,
}

fn map_file(path: &Path) -> Result<memmap2::Mmap, TileSetError> {
    map_file_kept(path).map(|(_, m)| m)
}

/// The mapping and the open file under it (to see whether it shrinks).
fn map_file_kept(path: &Path) -> Result<(std::fs::File, memmap2::Mmap), TileSetError> {
    let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    // SAFETY: the map is read-only and tile sets are replaced by rename, never rewritten in
    // place; a file truncated in place anyway is caught before each read of the Gaussians
    // (`TileSet::check_intact`) rather than read past its end.
    let m = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| io_err(path, e))?;
    Ok((f, m))
}

fn check_header(
    path: &Path,
    bytes: &[u8],
    magic: &[u8; 8],
    record: usize,
    expected_count: u64,
) -> Result<(), TileSetError> {
    if bytes.len() < HEADER || &bytes[..8] != magic {
        return Err(format_err(
            path,
            format!(
                "not a gsreloc tile file (expected magic {:?})",
                String::from_utf8_lossy(magic).trim_end_matches('\0')
            ),
        ));
    }
    let word = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    if word(8) != VERSION {
        return Err(format_err(
            path,
            format!(
                "format version {}, this build reads version {VERSION}",
                word(8)
            ),
        ));
    }
    let count = word(12) as u64;
    if count != expected_count {
        return Err(format_err(
            path,
            format!("holds {count} records, the manifest says {expected_count}"),
        ));
    }
    let want = HEADER as u64 + count * record as u64;
    if bytes.len() as u64 != want {
        return Err(format_err(
            path,
            format!(
                "{} bytes, expected {want} for {count} records (truncated or padded)",
                bytes.len()
            ),
        ));
    }
    Ok(())
}

impl TileSet {
    pub fn open(dir: &Path) -> Result<TileSet, TileSetError> {
        let manifest = read_manifest(&dir.join("manifest.toml"))?;
        let road = match &manifest.road {
            Some(entry) => Some(read_road(dir, entry)?),
            None => None,
        };
        let vpath = dir.join(&manifest.voxel_file.name);
        let voxels = map_file(&vpath)?;
        check_header(&vpath, &voxels, VOXEL_MAGIC, 32, manifest.voxels)?;
        check_whole_file(&vpath, &voxels, manifest.voxel_file.crc32)?;
        let gpath = dir.join(&manifest.gaussian_file.name);
        let (gaussian_handle, gaussians) = map_file_kept(&gpath)?;
        check_header(
            &gpath,
            &gaussians,
            GAUSS_MAGIC,
            GAUSSIAN_BYTES as usize,
            manifest.gaussians,
        )?;
        let records: &[VoxelRecord] = bytemuck::try_cast_slice(&voxels[HEADER..])
            .map_err(|e| format_err(&vpath, format!("voxel table not castable: {e}")))?;
        let mut end = 0u64;
        for (i, r) in records.iter().enumerate() {
            if i > 0 && records[i - 1].key >= r.key {
                return Err(format_err(&vpath, format!("voxel {i} is out of key order")));
            }
            if r.first as u64 != end || r.count == 0 {
                return Err(format_err(
                    &vpath,
                    format!(
                        "voxel {i} covers Gaussians {}..{}, expected to start at {end}",
                        r.first,
                        r.first as u64 + r.count as u64
                    ),
                ));
            }
            end += r.count as u64;
        }
        if end != manifest.gaussians {
            return Err(format_err(
                &vpath,
                format!(
                    "the voxels cover {end} Gaussians, the manifest says {}",
                    manifest.gaussians
                ),
            ));
        }
        let grid = VoxelGrid::new(
            records
                .iter()
                .map(|r| [r.centre[0] as f64, r.centre[1] as f64])
                .collect(),
        );
        Ok(TileSet {
            dir: dir.to_path_buf(),
            manifest,
            voxels,
            gaussians,
            gaussian_handle,
            grid,
            road,
        })
    }

    /// The road's height grid baked with the map, if it has one.
    pub fn road(&self) -> Option<&RoadGrid> {
        self.road.as_ref()
    }

    /// The camera of the drive the map was built from (query images must match it).
    pub fn camera(&self) -> Result<crate::geom::PinholeCamera, TileSetError> {
        self.manifest.source.camera.ok_or_else(|| {
            format_err(
                &self.dir.join("manifest.toml"),
                "the map records no camera (rebake it with this gsreloc-pack)",
            )
        })
    }

    pub fn voxels(&self) -> &[VoxelRecord] {
        // Checked castable in `open`.
        bytemuck::cast_slice(&self.voxels[HEADER..])
    }

    fn all_gaussians(&self) -> &[Gaussian] {
        bytemuck::cast_slice(&self.gaussians[HEADER..])
    }

    fn gaussian_path(&self) -> String {
        self.dir
            .join(&self.manifest.gaussian_file.name)
            .display()
            .to_string()
    }

    /// Whether the Gaussian file still holds what is mapped: a read past the end of a mapping
    /// of a file truncated since is SIGBUS. A check, not a lock (a truncation right after it
    /// still is one); every reader of the Gaussians makes it once before it reads.
    pub fn check_intact(&self) -> Result<(), TileSetError> {
        let now = self.gaussian_handle.metadata().map(|m| m.len());
        if now
            .as_ref()
            .is_ok_and(|&len| len >= self.gaussians.len() as u64)
        {
            return Ok(());
        }
        Err(TileSetError::Format {
            path: self.gaussian_path(),
            message: format!(
                "the file was truncated under the reader ({} of the {} bytes mapped): it was \
                 rewritten in place instead of replaced by a rename",
                now.map_or_else(|e| e.to_string(), |l| l.to_string()),
                self.gaussians.len()
            ),
        })
    }

    /// The Gaussians of voxel `index`, straight from the mapped file, checked against the
    /// voxel's CRC (and the file against truncation).
    pub fn gaussians_of(&self, index: usize) -> Result<&[Gaussian], TileSetError> {
        self.check_intact()?;
        self.voxel_gaussians(index)
    }

    /// The Gaussians of each voxel of `indices`, in order, straight from the mapped file: the
    /// file checked against truncation once, each voxel against its CRC.
    pub fn gaussians_of_each(&self, indices: &[usize]) -> Result<Vec<&[Gaussian]>, TileSetError> {
        self.check_intact()?;
        indices.iter().map(|&i| self.voxel_gaussians(i)).collect()
    }

    /// One voxel's Gaussians, CRC-checked; the caller has checked the file is intact.
    fn voxel_gaussians(&self, index: usize) -> Result<&[Gaussian], TileSetError> {
        let r = self
            .voxels()
            .get(index)
            .ok_or_else(|| TileSetError::Format {
                path: self.gaussian_path(),
                message: format!("no voxel {index}"),
            })?;
        let range = &self.all_gaussians()[r.first as usize..(r.first + r.count) as usize];
        let found = crc32fast::hash(bytemuck::cast_slice(range));
        if found != r.crc32 {
            return Err(TileSetError::Checksum {
                path: self.gaussian_path(),
                what: format!("voxel {index}"),
                expected: r.crc32,
                found,
            });
        }
        Ok(range)
    }

    /// Every Gaussian of the map, in voxel order, after checking every CRC: the start of a
    /// further training pass over a baked map.
    pub fn read_all(&self) -> Result<Vec<Gaussian>, TileSetError> {
        self.verify_all()?;
        Ok(self.all_gaussians().to_vec())
    }

    /// Voxels within `radius` of `(x, y)`, nearest first, with their distances.
    pub fn within(&self, x: f64, y: f64, radius: f64) -> Vec<(usize, f64)> {
        self.grid.within(x, y, radius)
    }

    /// Reads and checks everything: the Gaussian file's CRC and every voxel's.
    pub fn verify_all(&self) -> Result<(), TileSetError> {
        self.check_intact()?;
        let gpath = self.dir.join(&self.manifest.gaussian_file.name);
        let found = crc32fast::hash(&self.gaussians);
        if found != self.manifest.gaussian_file.crc32 {
            return Err(TileSetError::Checksum {
                path: gpath.display().to_string(),
                what: "whole file".into(),
                expected: self.manifest.gaussian_file.crc32,
                found,
            });
        }
        for i in 0..self.voxels().len() {
            self.voxel_gaussians(i)?;
        }
        Ok(())
    }
}
