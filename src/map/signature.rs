//! Signed maps: an ed25519 signature over the SHA-256 of every file of a tile set, kept in
//! the set as `signature.toml`. The manifest's CRC32s catch damage, not an adversary; the
//! signature says who baked the map, and that no byte of any file changed since. A tracker
//! given a trusted public key opens only a set whose every file, and nothing more, the
//! signature covers.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

pub use ed25519_dalek::SigningKey;
use ed25519_dalek::{Signature, Signer, Verifier, VerifyingKey};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The signature's file inside the set.
pub const SIGNATURE_FILE: &str = "signature.toml";
const FORMAT: &str = "gsreloc-map-signature";
const VERSION: u32 = 1;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SignatureToml {
    format: String,
    version: u32,
    /// The signer's public key (hex), for the reader's information: trust comes from the
    /// key the tracker is given, not from this.
    public_key: String,
    /// Every file of the set but this one, with its SHA-256 (hex).
    files: BTreeMap<String, String>,
    /// ed25519 over [`message`] of `files` (hex).
    signature: String,
}

fn at(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex<const N: usize>(s: &str) -> Option<[u8; N]> {
    let s = s.trim();
    if s.len() != 2 * N || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// The SHA-256 of each regular file in `dir` but the signature, by name.
fn digests(dir: &Path) -> Result<BTreeMap<String, String>, String> {
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(dir).map_err(|e| at(dir, e))? {
        let entry = entry.map_err(|e| at(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == SIGNATURE_FILE || !path.is_file() {
            continue;
        }
        let mut file = std::fs::File::open(&path).map_err(|e| at(&path, e))?;
        let mut hasher = Sha256::new();
        let mut chunk = vec![0u8; 1 << 20];
        loop {
            let n = file.read(&mut chunk).map_err(|e| at(&path, e))?;
            if n == 0 {
                break;
            }
            hasher.update(&chunk[..n]);
        }
        out.insert(name, hex(&hasher.finalize()));
    }
    Ok(out)
}

/// What is signed: the format, then one `name sha256` line a file, in name order.
fn message(files: &BTreeMap<String, String>) -> Vec<u8> {
    let mut m = format!("{FORMAT} {VERSION}\n");
    for (name, digest) in files {
        m.push_str(&format!("{name} {digest}\n"));
    }
    m.into_bytes()
}

/// Signs the set at `dir` with `key`, writing `signature.toml` (through a temporary file and
/// a rename).
pub fn sign(dir: &Path, key: &SigningKey) -> Result<(), String> {
    let files = digests(dir)?;
    let signature = key.sign(&message(&files));
    let toml = SignatureToml {
        format: FORMAT.into(),
        version: VERSION,
        public_key: hex(key.verifying_key().as_bytes()),
        files,
        signature: hex(&signature.to_bytes()),
    };
    let text = toml::to_string_pretty(&toml).map_err(|e| at(dir, e))?;
    let path = dir.join(SIGNATURE_FILE);
    let tmp = dir.join(format!(".{SIGNATURE_FILE}.tmp-{}", std::process::id()));
    std::fs::write(&tmp, text).map_err(|e| at(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| at(&path, e))
}

/// Checks that `key` signed the set at `dir` as it is now: the signature verifies, and it
/// covers every file there, each with the digest it has. Each refusal names its file.
pub fn verify(dir: &Path, key: &VerifyingKey) -> Result<(), String> {
    let path = dir.join(SIGNATURE_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(at(
                &path,
                "the map is not signed, and a trusted key was given",
            ))
        }
        Err(e) => return Err(at(&path, e)),
    };
    let sig: SignatureToml = toml::from_str(&text).map_err(|e| at(&path, e))?;
    if sig.format != FORMAT || sig.version != VERSION {
        return Err(at(
            &path,
            format!(
                "{} version {}, expected {FORMAT} version {VERSION}",
                sig.format, sig.version
            ),
        ));
    }
    let bytes = unhex::<64>(&sig.signature)
        .ok_or_else(|| at(&path, "the signature is not 128 hex digits"))?;
    key.verify(&message(&sig.files), &Signature::from_bytes(&bytes))
        .map_err(|_| at(&path, "the signature does not verify with the trusted key"))?;
    let now = digests(dir)?;
    for (name, digest) in &sig.files {
        match now.get(name) {
            None => return Err(at(&dir.join(name), "signed, but missing")),
            Some(d) if d != digest => {
                return Err(at(&dir.join(name), "changed since it was signed"))
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = now.keys().find(|n| !sig.files.contains_key(*n)) {
        return Err(at(&dir.join(extra), "not covered by the map's signature"));
    }
    Ok(())
}

/// A new key pair from the OS's randomness: the secret key file (hex, mode 0600) and the
/// public key file, neither of which may exist yet.
pub fn generate(secret: &Path, public: &Path) -> Result<VerifyingKey, String> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut seed = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut seed))
        .map_err(|e| format!("/dev/urandom: {e}"))?;
    let key = SigningKey::from_bytes(&seed);
    let create = |path: &Path, mode: u32, text: String| {
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(mode)
            .open(path)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .map_err(|e| at(path, e))
    };
    create(secret, 0o600, hex(&seed) + "\n")?;
    create(public, 0o644, hex(key.verifying_key().as_bytes()) + "\n")?;
    Ok(key.verifying_key())
}

pub fn read_signing_key(path: &Path) -> Result<SigningKey, String> {
    let text = std::fs::read_to_string(path).map_err(|e| at(path, e))?;
    let seed =
        unhex::<32>(&text).ok_or_else(|| at(path, "expected a secret key of 64 hex digits"))?;
    Ok(SigningKey::from_bytes(&seed))
}

pub fn read_verifying_key(path: &Path) -> Result<VerifyingKey, String> {
    let text = std::fs::read_to_string(path).map_err(|e| at(path, e))?;
    let bytes =
        unhex::<32>(&text).ok_or_else(|| at(path, "expected a public key of 64 hex digits"))?;
    VerifyingKey::from_bytes(&bytes).map_err(|e| at(path, format!("not a public key: {e}")))
}
