//! The UNIX-domain sockets the daemon listens on (frames in, poses out). A socket is made only
//! where nothing stands or a stale socket does (one no listener answers on); anything else at
//! the path is an error naming it, never removed. The socket gets its mode before the first
//! caller is served, each caller's uid is checked (SO_PEERCRED) against `allowed_uids`, and
//! on close the file is removed only if it is still the socket this listener made.

use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Who may connect: the socket file's mode, and the uids allowed besides.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SocketAccess {
    /// The socket file's permission bits, octal ("0600": the daemon's user only; "0660" with
    /// a group).
    pub mode: String,
    /// Uids allowed to connect (empty: whoever the mode lets in).
    pub allowed_uids: Vec<u32>,
}

impl Default for SocketAccess {
    fn default() -> Self {
        SocketAccess {
            mode: "0600".into(),
            allowed_uids: Vec::new(),
        }
    }
}

impl SocketAccess {
    /// The mode's bits, or an error naming the value.
    pub fn mode_bits(&self) -> Result<u32, String> {
        match u32::from_str_radix(self.mode.trim_start_matches("0o"), 8) {
            Ok(m) if m <= 0o777 => Ok(m),
            _ => Err(format!(
                "socket mode {:?}: expected octal permission bits such as \"0600\"",
                self.mode
            )),
        }
    }

    /// Whether a caller of `uid` may stay connected.
    pub fn allows(&self, uid: u32) -> bool {
        self.allowed_uids.is_empty() || self.allowed_uids.contains(&uid)
    }
}

/// A listening socket that removes its own file when dropped.
pub struct Listener {
    listener: UnixListener,
    path: PathBuf,
    /// Device and inode of the socket file this listener made.
    id: (u64, u64),
    access: SocketAccess,
    refused: u64,
}

fn at(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

/// Makes room for a socket at `path`: nothing to do where nothing is, a stale socket removed,
/// an error for a live socket or anything that is not a socket.
fn clear_stale(path: &Path) -> Result<(), String> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(at(path, e)),
    };
    if !meta.file_type().is_socket() {
        return Err(at(
            path,
            "exists and is not a socket; it is left as it is (choose another path)",
        ));
    }
    if UnixStream::connect(path).is_ok() {
        return Err(at(path, "another listener is live on this socket"));
    }
    std::fs::remove_file(path).map_err(|e| at(path, e))
}

impl Listener {
    /// Listens at `path` (non-blocking accepts) with `access`.
    pub fn bind(path: &Path, access: &SocketAccess) -> Result<Listener, String> {
        let mode = access.mode_bits()?;
        clear_stale(path)?;
        let listener = UnixListener::bind(path).map_err(|e| at(path, e))?;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
            .map_err(|e| at(path, e))?;
        let meta = std::fs::symlink_metadata(path).map_err(|e| at(path, e))?;
        listener.set_nonblocking(true).map_err(|e| at(path, e))?;
        Ok(Listener {
            listener,
            path: path.to_path_buf(),
            id: (meta.dev(), meta.ino()),
            access: access.clone(),
            refused: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Callers refused so far for their uid.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// The next waiting caller whose uid is allowed (`None` when none waits); a refused
    /// caller is dropped, counted and logged.
    pub fn accept(&mut self) -> std::io::Result<Option<UnixStream>> {
        loop {
            let stream = match self.listener.accept() {
                Ok((s, _)) => s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) => return Err(e),
            };
            match peer_uid(&stream) {
                Ok(uid) if self.access.allows(uid) => return Ok(Some(stream)),
                Ok(uid) => self.refuse(&format!("uid {uid} is not in allowed_uids")),
                Err(e) => self.refuse(&format!("its credentials cannot be read: {e}")),
            }
        }
    }

    fn refuse(&mut self, why: &str) {
        self.refused += 1;
        tracing::warn!(
            "{}: a caller was refused ({why}); {} refused so far",
            self.path.display(),
            self.refused
        );
    }
}

impl Drop for Listener {
    fn drop(&mut self) {
        // Only the socket this listener made: a file put at the path since is not ours.
        let ours = std::fs::symlink_metadata(&self.path)
            .is_ok_and(|m| m.file_type().is_socket() && (m.dev(), m.ino()) == self.id);
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// The uid of the process at the other end (SO_PEERCRED).
pub fn peer_uid(stream: &UnixStream) -> std::io::Result<u32> {
    let mut cred = libc::ucred {
        pid: 0,
        uid: 0,
        gid: 0,
    };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: the fd is a connected UNIX socket owned by `stream` for the whole call;
    // `cred` and `len` are valid for writes of the sizes given.
    let rc = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    match rc {
        0 => Ok(cred.uid),
        _ => Err(std::io::Error::last_os_error()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::ScratchDir;

    fn dir(name: &str) -> ScratchDir {
        ScratchDir::new(&format!("unix-{name}")).unwrap()
    }

    #[test]
    fn a_file_at_the_path_is_never_removed() {
        let d = dir("file");
        let victim = d.join("victim.txt");
        std::fs::write(&victim, "precious data").unwrap();
        let e = Listener::bind(&victim, &SocketAccess::default())
            .err()
            .unwrap();
        assert!(
            e.contains("victim.txt") && e.contains("not a socket"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious data");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn a_stale_socket_is_replaced_and_a_live_one_refused() {
        let d = dir("stale");
        let p = d.join("s.sock");
        drop(UnixListener::bind(&p).unwrap()); // leaves a socket no one listens on
        let live = Listener::bind(&p, &SocketAccess::default()).unwrap();
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let e = Listener::bind(&p, &SocketAccess::default()).err().unwrap();
        assert!(e.contains("live"), "{e}");
        drop(live);
        assert!(!p.exists(), "the listener removes its own socket");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn callers_of_other_uids_are_refused_and_counted() {
        let d = dir("uid");
        let p = d.join("s.sock");
        // SAFETY: getuid has no preconditions.
        let me = unsafe { libc::getuid() };
        let others = SocketAccess {
            mode: "0660".into(),
            allowed_uids: vec![me.wrapping_add(1)],
        };
        let mut l = Listener::bind(&p, &others).unwrap();
        let _c = UnixStream::connect(&p).unwrap();
        assert!(l.accept().unwrap().is_none(), "our own uid is not allowed");
        assert_eq!(l.refused(), 1);
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o660);
        drop(l);
        let mut l = Listener::bind(&p, &SocketAccess::default()).unwrap();
        let _c = UnixStream::connect(&p).unwrap();
        assert!(l.accept().unwrap().is_some());
        assert_eq!(l.refused(), 0);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn modes_are_octal_or_a_clear_error() {
        let a = |m: &str| SocketAccess {
            mode: m.into(),
            allowed_uids: vec![],
        };
        assert_eq!(a("0600").mode_bits(), Ok(0o600));
        assert_eq!(a("0o660").mode_bits(), Ok(0o660));
        assert!(a("0999").mode_bits().unwrap_err().contains("0999"));
        assert!(a("1777").mode_bits().is_err());
    }
}
