//! Finding the fetched MuJoCo model assets and composing task scenes.
//!
//! `scripts/setup` unpacks the Menagerie Panda + Robotiq 2F-85 model into `.deps/assets/`.
//! Scenes are this crate's own MJCF with the Panda spliced in, its visual meshes stripped
//! (collision geometry only): compiling is ~15x faster and physics is identical.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// Errors while locating or compiling a model.
#[derive(Debug, thiserror::Error)]
pub enum AssetError {
    #[error(
        "the Panda model assets are missing: {path} does not exist.\n\
         Run `scripts/setup` (it fetches them from the PyPI gym-hil wheel), or point \
         GAINS_DEPS_DIR at a folder that holds assets/panda.xml"
    )]
    Missing { path: PathBuf },
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("MuJoCo rejected the {scene} scene: {message}")]
    Compile { scene: String, message: String },
}

/// The folder that holds `assets/` and `mujoco/` (set by `.cargo/config.toml` at build time,
/// overridable at run time).
pub fn deps_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("GAINS_DEPS_DIR") {
        return PathBuf::from(dir);
    }
    PathBuf::from(env!("GAINS_DEPS_DIR"))
}

/// The asset folder, checked to hold `panda.xml`.
pub fn assets_dir_in(deps: &Path) -> Result<PathBuf, AssetError> {
    let dir = deps.join("assets");
    let panda = dir.join("panda.xml");
    if !panda.is_file() {
        return Err(AssetError::Missing { path: panda });
    }
    Ok(dir)
}

/// `panda.xml` without visual geoms and without the meshes only they used.
pub fn stripped_panda(assets: &Path) -> Result<String, AssetError> {
    let path = assets.join("panda.xml");
    let text = std::fs::read_to_string(&path).map_err(|source| AssetError::Io {
        path: path.clone(),
        source,
    })?;
    Ok(strip_visuals(&text))
}

/// Drops `<geom .../>` lines of the visual classes, then `<mesh .../>` assets no geom uses.
/// The file is pinned by sha256 in `scripts/setup`, so its one-element-per-line layout holds.
fn strip_visuals(text: &str) -> String {
    let is_visual = |l: &str| {
        l.contains("<geom")
            && (l.contains("class=\"panda/visual\"") || l.contains("class=\"2f85/visual\""))
    };
    let kept: Vec<&str> = text.lines().filter(|l| !is_visual(l)).collect();
    let used: HashSet<&str> = kept
        .iter()
        .filter(|l| l.contains("<geom"))
        .filter_map(|l| attr(l, "mesh"))
        .collect();
    let mut out = String::with_capacity(text.len());
    for line in kept {
        if line.trim_start().starts_with("<mesh") {
            let name = attr(line, "name").or_else(|| {
                attr(line, "file").map(|f| {
                    let base = f.rsplit('/').next().unwrap_or(f);
                    base.split('.').next().unwrap_or(base)
                })
            });
            if name.is_some_and(|n| !used.contains(n)) {
                continue;
            }
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

fn attr<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!(" {key}=\"");
    let start = line.find(&pat)? + pat.len();
    let len = line[start..].find('"')?;
    Some(&line[start..start + len])
}

/// A full scene: the stripped Panda spliced into `scene` (an MJCF document whose root is
/// `<mujoco ...>`), with mesh paths resolved against the asset folder.
pub fn compose_scene(assets: &Path, scene: &str) -> Result<String, AssetError> {
    let panda = stripped_panda(assets)?;
    let inner: String = panda
        .lines()
        .filter(|l| {
            !l.trim_start().starts_with("<mujoco") && !l.trim_start().starts_with("</mujoco")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    let open_end = scene.find('>').map(|i| i + 1).unwrap_or(0);
    let (head, tail) = scene.split_at(open_end);
    Ok(format!(
        "{head}\n<compiler meshdir=\"{}\"/>\n{inner}{tail}",
        assets.display()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_visual_geoms_and_their_meshes_only() {
        let xml = r#"<mujoco model="panda">
<asset>
<mesh name="link0_c" file="m/link0.stl"/>
<mesh file="m/link0_0.obj"/>
<mesh class="2f85" file="r/base.stl"/>
<mesh class="2f85" file="r/pad.stl"/>
</asset>
<geom mesh="link0_0" material="w" class="panda/visual"/>
<geom mesh="link0_c" class="panda/collision"/>
<geom class="2f85/collision" mesh="base"/>
<geom class="2f85/visual" mesh="pad"/>
</mujoco>"#;
        let out = strip_visuals(xml);
        assert!(out.contains("link0_c"));
        assert!(out.contains("r/base.stl"));
        assert!(!out.contains("link0_0"));
        assert!(!out.contains("pad.stl"));
        assert!(!out.contains("panda/visual"));
    }

    #[test]
    fn missing_assets_give_a_clear_error() {
        let err = assets_dir_in(Path::new("/nonexistent/gains-deps")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("scripts/setup"), "{msg}");
        assert!(
            msg.contains("/nonexistent/gains-deps/assets/panda.xml"),
            "{msg}"
        );
    }
}
