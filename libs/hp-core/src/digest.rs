//! Content digests: BLAKE3 over explicit, versioned byte encodings.
//!
//! Cache keys and artifact identities are built only from these functions — never from
//! mtimes, absolute paths or `std::hash` (whose output may change between Rust releases
//! and processes).

use std::fmt;
use std::fs;
use std::io;
use std::path::Path;

/// A 256-bit BLAKE3 digest, shown as 64 lowercase hex characters.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Digest(pub [u8; 32]);

impl Digest {
    pub fn to_hex(&self) -> String {
        const HEX: &[u8; 16] = b"0123456789abcdef";
        let mut out = String::with_capacity(64);
        for b in self.0 {
            out.push(HEX[usize::from(b >> 4)] as char);
            out.push(HEX[usize::from(b & 15)] as char);
        }
        out
    }

    pub fn from_hex(s: &str) -> Option<Digest> {
        fn nibble(c: u8) -> Option<u8> {
            match c {
                b'0'..=b'9' => Some(c - b'0'),
                b'a'..=b'f' => Some(c - b'a' + 10),
                _ => None,
            }
        }
        let s = s.as_bytes();
        if s.len() != 64 {
            return None;
        }
        let mut out = [0u8; 32];
        for (i, byte) in out.iter_mut().enumerate() {
            *byte = (nibble(s[2 * i])? << 4) | nibble(s[2 * i + 1])?;
        }
        Some(Digest(out))
    }
}

impl fmt::Display for Digest {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_hex())
    }
}

impl fmt::Debug for Digest {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Digest({})", &self.to_hex()[..12])
    }
}

/// Builds a digest from typed, length-prefixed fields, so that no two different field
/// sequences encode to the same bytes.
pub struct KeyBuilder {
    hasher: blake3::Hasher,
}

impl KeyBuilder {
    /// Start a key in a named domain (e.g. `"hp-task-key/1"`).
    pub fn new(domain: &str) -> Self {
        let mut k = KeyBuilder {
            hasher: blake3::Hasher::new(),
        };
        k.bytes(domain.as_bytes());
        k
    }

    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.hasher.update(&(b.len() as u64).to_le_bytes());
        self.hasher.update(b);
        self
    }

    pub fn str(&mut self, s: &str) -> &mut Self {
        self.bytes(s.as_bytes())
    }

    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.hasher.update(&v.to_le_bytes());
        self
    }

    pub fn digest(&mut self, d: &Digest) -> &mut Self {
        self.hasher.update(&d.0);
        self
    }

    pub fn finish(&self) -> Digest {
        Digest(*self.hasher.finalize().as_bytes())
    }
}

/// BLAKE3 of a file's bytes, streamed, with its size.
pub fn hash_file_bytes(path: &Path) -> io::Result<(u64, Digest)> {
    let mut hasher = blake3::Hasher::new();
    hasher.update_reader(fs::File::open(path)?)?;
    Ok((hasher.count(), Digest(*hasher.finalize().as_bytes())))
}

/// The identity of one file's content (its name is not part of it).
pub fn file_digest(size: u64, content: &Digest) -> Digest {
    let mut k = KeyBuilder::new("hp-file/1");
    k.u64(size).digest(content);
    k.finish()
}

/// The identity of a directory tree: every entry's relative path (sorted, `/`-separated),
/// kind, size and content hash. Symbolic links and non-UTF-8 names are rejected, since
/// they cannot be hashed portably.
pub fn hash_tree(root: &Path) -> io::Result<Digest> {
    tree_digest(root, None)
}

/// The identity of a raw input folder (a ROS 2 bag, a capture): as [`hash_tree`], but
/// symbolic links are followed and hashed as what they point to, so a folder whose files
/// are links (git-annex, DVC's link cache, data on another disk) has the digest of the
/// same folder holding the files, and a change behind a link changes it. A dangling link
/// or a folder link back into its own ancestors is an error naming it.
pub fn hash_input_tree(root: &Path) -> io::Result<Digest> {
    let mut ancestors = vec![fs::canonicalize(root)?];
    tree_digest(root, Some(&mut ancestors))
}

fn tree_digest(root: &Path, follow: Option<&mut Vec<std::path::PathBuf>>) -> io::Result<Digest> {
    let mut entries = Vec::new();
    walk(root, "", &mut entries, follow)?;
    entries.sort();
    let mut k = KeyBuilder::new("hp-tree/1");
    k.u64(entries.len() as u64);
    for (rel, kind, size, content) in &entries {
        k.str(rel).u64(u64::from(*kind)).u64(*size);
        if let Some(c) = content {
            k.digest(c);
        }
    }
    Ok(k.finish())
}

type Entry = (String, u8, u64, Option<Digest>);

/// `follow`: `None` refuses symbolic links (artifacts); `Some(ancestors)` follows them,
/// with the canonical folders being walked, to refuse a loop.
fn walk(
    dir: &Path,
    prefix: &str,
    out: &mut Vec<Entry>,
    mut follow: Option<&mut Vec<std::path::PathBuf>>,
) -> io::Result<()> {
    for entry in fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name();
        let name = name.to_str().ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                format!("non-UTF-8 file name under {}", dir.display()),
            )
        })?;
        let rel = if prefix.is_empty() {
            name.to_string()
        } else {
            format!("{prefix}/{name}")
        };
        let mut ft = entry.file_type()?;
        if ft.is_symlink() {
            let Some(ancestors) = follow.as_deref_mut() else {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!("symbolic link {} in an artifact", entry.path().display()),
                ));
            };
            let target = fs::canonicalize(entry.path()).map_err(|e| {
                io::Error::new(
                    e.kind(),
                    format!("symbolic link {}: {e}", entry.path().display()),
                )
            })?;
            if ancestors.contains(&target) {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!(
                        "symbolic link {} loops back to {}",
                        entry.path().display(),
                        target.display()
                    ),
                ));
            }
            ft = fs::metadata(&target)?.file_type();
        }
        if ft.is_dir() {
            out.push((rel.clone(), 1, 0, None));
            match follow.as_deref_mut() {
                Some(ancestors) => {
                    ancestors.push(fs::canonicalize(entry.path())?);
                    walk(&entry.path(), &rel, out, Some(&mut *ancestors))?;
                    ancestors.pop();
                }
                None => walk(&entry.path(), &rel, out, None)?,
            }
        } else {
            let (size, d) = hash_file_bytes(&entry.path())?;
            out.push((rel, 0, size, Some(d)));
        }
    }
    Ok(())
}

/// The total size in bytes of the regular files under `root`.
pub fn tree_size(root: &Path) -> io::Result<u64> {
    let mut total = 0;
    if root.is_file() {
        return Ok(root.metadata()?.len());
    }
    for entry in fs::read_dir(root)? {
        let entry = entry?;
        let ft = entry.file_type()?;
        if ft.is_dir() {
            total += tree_size(&entry.path())?;
        } else if ft.is_file() {
            total += entry.metadata()?.len();
        }
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_trees_follow_links_and_artifacts_refuse_them() {
        let base = std::env::temp_dir().join(format!("hp-digest-links-{}", std::process::id()));
        let _ = fs::remove_dir_all(&base);
        let (real, linked, elsewhere) = (
            base.join("real"),
            base.join("linked"),
            base.join("elsewhere"),
        );
        for d in [&real, &linked, &elsewhere] {
            fs::create_dir_all(d.join("sub")).unwrap();
        }
        fs::write(real.join("a.mcap"), b"bytes").unwrap();
        fs::write(real.join("sub/m.yaml"), b"yaml").unwrap();
        fs::write(elsewhere.join("a.mcap"), b"bytes").unwrap();
        fs::write(elsewhere.join("sub/m.yaml"), b"yaml").unwrap();
        std::os::unix::fs::symlink(elsewhere.join("a.mcap"), linked.join("a.mcap")).unwrap();
        fs::remove_dir(linked.join("sub")).unwrap();
        std::os::unix::fs::symlink(elsewhere.join("sub"), linked.join("sub")).unwrap();

        // The same content, through links or not: the same digest.
        let want = hash_tree(&real).unwrap();
        assert_eq!(hash_input_tree(&real).unwrap(), want);
        assert_eq!(hash_input_tree(&linked).unwrap(), want);
        // A change behind a link is a change of the input.
        fs::write(elsewhere.join("a.mcap"), b"other").unwrap();
        assert_ne!(hash_input_tree(&linked).unwrap(), want);
        // Artifacts refuse links; a dangling link and a loop are named.
        let e = hash_tree(&linked).unwrap_err().to_string();
        assert!(
            e.contains("symbolic link") && e.contains("in an artifact"),
            "{e}"
        );
        std::os::unix::fs::symlink(base.join("nowhere"), linked.join("gone")).unwrap();
        let e = hash_input_tree(&linked).unwrap_err().to_string();
        assert!(e.contains("gone"), "{e}");
        fs::remove_file(linked.join("gone")).unwrap();
        std::os::unix::fs::symlink(&linked, linked.join("sub2")).unwrap();
        let e = hash_input_tree(&linked).unwrap_err().to_string();
        assert!(e.contains("sub2") && e.contains("loops back"), "{e}");
        fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn hex_round_trip() {
        let d = KeyBuilder::new("x").finish();
        assert_eq!(Digest::from_hex(&d.to_hex()), Some(d));
        assert_eq!(Digest::from_hex("zz"), None);
        assert_eq!(Digest::from_hex(&"A".repeat(64)), None, "lowercase only");
        let mut bytes = [0u8; 32];
        bytes[0] = 0xab;
        bytes[31] = 0x0f;
        let hex = Digest(bytes).to_hex();
        assert_eq!(&hex[..2], "ab");
        assert_eq!(&hex[62..], "0f");
    }

    #[test]
    fn length_prefix_separates_fields() {
        let a = KeyBuilder::new("t").str("ab").str("c").finish();
        let b = KeyBuilder::new("t").str("a").str("bc").finish();
        assert_ne!(a, b);
    }

    #[test]
    fn blake3_known_answer() {
        // BLAKE3("") from the specification's test vectors.
        let (size, d) = {
            let dir = std::env::temp_dir().join(format!("hp-digest-{}", std::process::id()));
            fs::create_dir_all(&dir).unwrap();
            let p = dir.join("empty");
            fs::write(&p, b"").unwrap();
            let r = hash_file_bytes(&p).unwrap();
            fs::remove_dir_all(&dir).unwrap();
            r
        };
        assert_eq!(size, 0);
        assert_eq!(
            d.to_hex(),
            "af1349b9f5f9a1a6a0404dea36dcc9499bcb25c9adc112b7cc9a93cae41f3262"
        );
    }

    #[test]
    fn tree_hash_depends_on_names_and_content_not_order() {
        let base = std::env::temp_dir().join(format!("hp-tree-{}", std::process::id()));
        let (a, b) = (base.join("a"), base.join("b"));
        for d in [&a, &b] {
            fs::create_dir_all(d.join("sub")).unwrap();
        }
        fs::write(a.join("x"), b"1").unwrap();
        fs::write(a.join("sub/y"), b"2").unwrap();
        fs::write(b.join("sub/y"), b"2").unwrap();
        fs::write(b.join("x"), b"1").unwrap();
        assert_eq!(hash_tree(&a).unwrap(), hash_tree(&b).unwrap());
        fs::write(b.join("x"), b"3").unwrap();
        assert_ne!(hash_tree(&a).unwrap(), hash_tree(&b).unwrap());
        fs::write(b.join("x"), b"1").unwrap();
        fs::rename(b.join("x"), b.join("z")).unwrap();
        assert_ne!(hash_tree(&a).unwrap(), hash_tree(&b).unwrap());
        fs::remove_dir_all(&base).unwrap();
    }
}
