//! Files written whole or not at all: a reader, or a run resumed after a kill, sees
//! the old content or the new, never a torn mix.

use std::fs;
use std::io::Write;
use std::path::Path;

/// Writes `files` into `parent/name/` atomically: into a temporary folder first, each
/// file synced, then renamed into place and the parent synced, so a reader (or a
/// resumed run after a kill) sees the whole folder or none of it. A folder already
/// in place (the same cell finished by another process) is kept.
pub fn write_folder(parent: &Path, name: &str, files: &[(&str, String)]) -> std::io::Result<()> {
    fs::create_dir_all(parent)?;
    let tmp = parent.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp)?;
    }
    fs::create_dir(&tmp)?;
    for (file, text) in files {
        let mut f = fs::File::create(tmp.join(file))?;
        f.write_all(text.as_bytes())?;
        f.sync_all()?;
    }
    let target = parent.join(name);
    match fs::rename(&tmp, &target) {
        Ok(()) => {}
        Err(_) if target.is_dir() => {
            fs::remove_dir_all(&tmp)?;
        }
        Err(e) => return Err(e),
    }
    fs::File::open(parent)?.sync_all()
}

/// Writes `text` to `path` atomically: a synced temporary file renamed into place,
/// then the folder synced so the rename itself survives a crash.
pub fn write_file(path: &Path, text: &str) -> std::io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(
        ".tmp-{}-{}",
        name.unwrap_or_default(),
        std::process::id()
    ));
    let mut f = fs::File::create(&tmp)?;
    f.write_all(text.as_bytes())?;
    f.sync_all()?;
    fs::rename(&tmp, path)?;
    match path.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => fs::File::open(parent)?.sync_all(),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_is_written_whole_and_an_existing_one_is_kept() {
        let parent = std::env::temp_dir().join(format!("pfmarl-files-{}", std::process::id()));
        let _ = fs::remove_dir_all(&parent);
        write_folder(
            &parent,
            "a",
            &[("x.txt", "one".into()), ("y.txt", "two".into())],
        )
        .unwrap();
        assert_eq!(fs::read_to_string(parent.join("a/y.txt")).unwrap(), "two");
        // A second writer of the same folder leaves the first and no temporary.
        write_folder(&parent, "a", &[("x.txt", "other".into())]).unwrap();
        assert_eq!(fs::read_to_string(parent.join("a/x.txt")).unwrap(), "one");
        // A file is replaced whole, and leaves no temporary beside it.
        write_file(&parent.join("f.json"), "first").unwrap();
        write_file(&parent.join("f.json"), "second").unwrap();
        assert_eq!(fs::read_to_string(parent.join("f.json")).unwrap(), "second");
        let mut names: Vec<String> = fs::read_dir(&parent)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, vec!["a".to_string(), "f.json".to_string()]);
        fs::remove_dir_all(&parent).unwrap();
    }
}
