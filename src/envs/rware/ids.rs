//! The 228 registered gymnasium ids `rware-{size}-{N}ag{diff}-v2` (rware's `__init__.py`).

use thiserror::Error;

use super::config::{RewardType, RwareConfig};

/// The four preset sizes: name, `shelf_rows`, `shelf_columns`.
const SIZES: [(&str, usize, usize); 4] = [
    ("tiny", 1, 3),
    ("small", 2, 3),
    ("medium", 2, 5),
    ("large", 3, 5),
];

/// The difficulty suffixes and their queue factor, as numerator / 2.
const DIFFICULTIES: [(&str, usize); 3] = [("-easy", 4), ("", 2), ("-hard", 1)];

/// An id that `import rware` does not register.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
#[error(
    "{0:?} is not a registered rware id; ids look like rware-tiny-2ag-v2, rware-small-4ag-hard-v2 (sizes tiny|small|medium|large, 1..19 agents, difficulty -easy|(none)|-hard)"
)]
pub struct UnknownRwareId(pub String);

/// The config `gym.make(id)` builds.
///
/// `request_queue_size = int(N × f)` with f = 2, 1, 0.5, so `-hard` with one
/// agent has an empty queue, exactly as the package registers it.
pub fn parse_rware_id(id: &str) -> Result<RwareConfig, UnknownRwareId> {
    let unknown = || UnknownRwareId(id.to_string());
    let rest = id.strip_prefix("rware-").ok_or_else(unknown)?;
    let rest = rest.strip_suffix("-v2").ok_or_else(unknown)?;
    let (size, rest) = rest.split_once('-').ok_or_else(unknown)?;
    let &(_, shelf_rows, shelf_columns) = SIZES
        .iter()
        .find(|(name, ..)| *name == size)
        .ok_or_else(unknown)?;
    let ag = rest.find("ag").ok_or_else(unknown)?;
    let n: usize = rest[..ag]
        .parse()
        .ok()
        .filter(|n| (1..=19).contains(n) && !rest[..ag].starts_with('0'))
        .ok_or_else(unknown)?;
    let diff = &rest[ag + 2..];
    let &(_, half_factor) = DIFFICULTIES
        .iter()
        .find(|(name, _)| *name == diff)
        .ok_or_else(unknown)?;
    Ok(RwareConfig::new(
        shelf_columns,
        8,
        shelf_rows,
        n,
        0,
        1,
        n * half_factor / 2,
        None,
        Some(500),
        RewardType::Individual,
    ))
}

/// Every registered id, in the package's registration order (size, difficulty, N).
pub fn registered_rware_ids() -> Vec<String> {
    let mut ids = Vec::with_capacity(228);
    for (size, ..) in SIZES {
        for (diff, _) in DIFFICULTIES {
            for n in 1..=19 {
                ids.push(format!("rware-{size}-{n}ag{diff}-v2"));
            }
        }
    }
    ids
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_with_truncated_queue_sizes() {
        let c = parse_rware_id("rware-tiny-2ag-v2").unwrap();
        assert_eq!(
            (
                c.shelf_rows,
                c.shelf_columns,
                c.n_agents,
                c.request_queue_size
            ),
            (1, 3, 2, 2)
        );
        assert_eq!(
            parse_rware_id("rware-small-3ag-easy-v2")
                .unwrap()
                .request_queue_size,
            6
        );
        assert_eq!(
            parse_rware_id("rware-large-19ag-hard-v2")
                .unwrap()
                .request_queue_size,
            9
        );
        assert_eq!(
            parse_rware_id("rware-medium-1ag-hard-v2")
                .unwrap()
                .request_queue_size,
            0
        );
        assert_eq!(registered_rware_ids().len(), 228);
        // Crowded easy presets ask for as many requests as there are shelves (or
        // more): the package crashes on them (at the first delivery, or in reset),
        // so building them is refused with a clear error instead.
        let mut refused = Vec::new();
        for id in registered_rware_ids() {
            let c = parse_rware_id(&id).unwrap();
            if c.build().is_err() {
                refused.push(id);
            }
        }
        assert_eq!(
            refused,
            [
                "rware-tiny-16ag-easy-v2",
                "rware-tiny-17ag-easy-v2",
                "rware-tiny-18ag-easy-v2",
                "rware-tiny-19ag-easy-v2"
            ]
        );
    }

    #[test]
    fn unregistered_ids_are_refused() {
        for id in [
            "rware-tiny-0ag-v2",
            "rware-tiny-20ag-v2",
            "rware-tiny-02ag-v2",
            "rware-huge-2ag-v2",
            "rware-tiny-2ag-v1",
            "rware-tiny-2ag-medium-v2",
            "rware-img-tiny-2ag-v2",
        ] {
            assert!(parse_rware_id(id).is_err(), "{id}");
        }
    }
}
