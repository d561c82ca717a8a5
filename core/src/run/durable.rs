//! A directory replaced whole or not at all (an agent's checkpoint: weights, replay, sidecar
//! and progress must come from the same moment). The new contents are written beside it
//! (`<dir>.new`), flushed to disk, and swapped in by two renames; a process killed at any point
//! leaves either the old directory or the new one complete, and [`recover`] finds it.

use std::path::{Path, PathBuf};

fn sibling(dir: &Path, tag: &str) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.with_file_name(format!("{name}.{tag}"))
}

fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_file() {
            std::fs::File::open(&path)?.sync_all()?;
        }
    }
    std::fs::File::open(dir)?.sync_all()
}

/// Replaces `dir` with what `write` puts into the (fresh) directory it is given.
pub fn replace_dir<E>(dir: &Path, write: impl FnOnce(&Path) -> Result<(), E>) -> Result<(), E>
where
    E: From<std::io::Error>,
{
    let staging = sibling(dir, "new");
    let old = sibling(dir, "old");
    if staging.exists() {
        std::fs::remove_dir_all(&staging)?;
    }
    std::fs::create_dir_all(&staging)?;
    write(&staging)?;
    sync_tree(&staging)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    if dir.exists() {
        std::fs::rename(dir, &old)?;
    }
    std::fs::rename(&staging, dir)?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::File::open(parent)?.sync_all()?;
    }
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

/// After a crash: puts the last complete directory back at `dir` and drops what was half done.
/// Killed between the two renames, `<dir>.new` is complete (it was flushed before them); killed
/// while writing it, `dir` itself is the last complete one.
pub fn recover(dir: &Path) -> std::io::Result<()> {
    let (staging, old) = (sibling(dir, "new"), sibling(dir, "old"));
    if !dir.exists() {
        if staging.exists() {
            std::fs::rename(&staging, dir)?;
        } else if old.exists() {
            std::fs::rename(&old, dir)?;
        }
    }
    for leftover in [staging, old] {
        if leftover.exists() {
            std::fs::remove_dir_all(&leftover)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> std::io::Result<()> {
        std::fs::write(dir.join("a"), text)?;
        std::fs::write(dir.join("b"), text)
    }

    fn read(dir: &Path) -> (String, String) {
        let r = |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_default();
        (r("a"), r("b"))
    }

    #[test]
    fn a_replaced_directory_is_all_new_and_a_failed_write_leaves_the_old_whole() {
        let root = tempfile::tempdir().expect("tempdir");
        let dir = root.path().join("ckpt");
        replace_dir(&dir, |d| write(d, "1")).expect("first");
        replace_dir(&dir, |d| write(d, "2")).expect("second");
        assert_eq!(read(&dir), ("2".into(), "2".into()));
        let failed = replace_dir(&dir, |d| {
            std::fs::write(d.join("a"), "3")?;
            Err(std::io::Error::other("killed mid-write"))
        });
        assert!(failed.is_err());
        recover(&dir).expect("recover");
        assert_eq!(read(&dir), ("2".into(), "2".into()), "the last complete checkpoint");
        assert!(!sibling(&dir, "new").exists());
    }

    #[test]
    fn killed_between_the_renames_the_new_directory_is_taken() {
        let root = tempfile::tempdir().expect("tempdir");
        let dir = root.path().join("ckpt");
        replace_dir(&dir, |d| write(d, "1")).expect("first");
        // What a kill after the first rename leaves: the old one aside, the new one complete.
        std::fs::rename(&dir, sibling(&dir, "old")).expect("aside");
        std::fs::create_dir_all(sibling(&dir, "new")).expect("new");
        write(&sibling(&dir, "new"), "2").expect("write");
        recover(&dir).expect("recover");
        assert_eq!(read(&dir), ("2".into(), "2".into()));
        assert!(!sibling(&dir, "old").exists() && !sibling(&dir, "new").exists());
    }
}
