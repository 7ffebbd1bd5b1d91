//! The gymnasium ids lbforaging 2.0.0 registers (lbforaging's `__init__.py`), parsed into configs.

use super::config::LbfConfig;
use thiserror::Error;

/// An id that lbforaging does not register.
#[derive(Debug, Error, PartialEq, Eq)]
#[error(
    "unknown LBF env id '{id}': expected Foraging[-2s]-{{s}}x{{s}}-{{p}}p-{{f}}f[-coop]-v3 with s in 5..=19, p in 2..=9, f in 1..=4 (e.g. Foraging-2s-8x8-2p-2f-v3), or the grid family Foraging-grid[-{{k}}s]-{{s}}x{{s}}-{{p}}p-{{f}}f[-coop]-v3 with k in 1..s"
)]
pub struct UnknownLbfId {
    /// The id as given.
    pub id: String,
}

/// Parses a registered id into the exact kwargs lbforaging registers for it.
///
/// Both families are accepted: the 1920 ids registered on import and the
/// `Foraging-grid-*` ids of `register_grid_envs()` (which cannot be constructed
/// in Python under gymnasium >= 1.0, but work here; they pass no `penalty`).
pub fn parse_lbf_id(id: &str) -> Result<LbfConfig, UnknownLbfId> {
    parse(id).ok_or_else(|| UnknownLbfId { id: id.to_string() })
}

fn parse(id: &str) -> Option<LbfConfig> {
    let rest = id.strip_prefix("Foraging")?.strip_suffix("-v3")?;
    let (rest, coop) = match rest.strip_suffix("-coop") {
        Some(r) => (r, true),
        None => (rest, false),
    };
    let mut parts: Vec<&str> = rest.split('-').collect();
    if parts.first() != Some(&"") {
        return None;
    }
    parts.remove(0);
    let grid = parts.first() == Some(&"grid");
    if grid {
        parts.remove(0);
    }
    // An optional sight part, then exactly size, players, food.
    let sight_part = if parts.len() == 4 {
        Some(parts.remove(0))
    } else {
        None
    };
    let [size, players, food] = parts.as_slice() else {
        return None;
    };
    let (a, b) = size.split_once('x')?;
    let s = number(a)?;
    if number(b)? != s || !(5..=19).contains(&s) {
        return None;
    }
    let p = number(players.strip_suffix('p')?)?;
    let f = number(food.strip_suffix('f')?)?;
    if !(2..=9).contains(&p) || !(1..=4).contains(&f) {
        return None;
    }
    let sight = match (grid, sight_part) {
        (false, None) => s,
        (false, Some("2s")) => 2,
        (true, None) => s,
        // The grid family omits `-{k}s` when k == s, so `-{s}s` is not registered.
        (true, Some(k)) => {
            let k = number(k.strip_suffix('s')?)?;
            if !(1..s).contains(&k) {
                return None;
            }
            k
        }
        _ => return None,
    };
    let mut config = LbfConfig::new(p, 1, 2, 1, None, (s, s), f, sight, 50, coop);
    config.grid_observation = grid;
    Some(config)
}

/// A decimal number without sign or leading zeros.
fn number(text: &str) -> Option<usize> {
    if text.is_empty() || (text.len() > 1 && text.starts_with('0')) {
        return None;
    }
    if !text.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    text.parse().ok()
}

/// Every id lbforaging registers on import, in no particular order (1920 of them).
pub fn registered_lbf_ids() -> Vec<String> {
    let mut ids = Vec::with_capacity(1920);
    for s in 5..20 {
        for p in 2..10 {
            for f in 1..5 {
                for coop in ["", "-coop"] {
                    for part in ["", "-2s"] {
                        ids.push(format!("Foraging{part}-{s}x{s}-{p}p-{f}f{coop}-v3"));
                    }
                }
            }
        }
    }
    ids
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registered_ids_parse_with_their_kwargs() {
        let ids = registered_lbf_ids();
        assert_eq!(ids.len(), 1920);
        for id in &ids {
            let c = parse_lbf_id(id).unwrap_or_else(|e| panic!("{e}"));
            c.validate().unwrap();
            assert_eq!(c.force_coop, id.contains("-coop"));
            assert_eq!(c.sight == 2, id.contains("-2s"));
        }
        let c = parse_lbf_id("Foraging-2s-8x8-2p-2f-v3").unwrap();
        assert_eq!(c, LbfConfig::new(2, 1, 2, 1, None, (8, 8), 2, 2, 50, false));
        let c = parse_lbf_id("Foraging-10x10-3p-3f-coop-v3").unwrap();
        assert_eq!(
            (c.sight, c.players, c.max_num_food, c.force_coop),
            (10, 3, 3, true)
        );
    }

    #[test]
    fn grid_ids_parse() {
        let c = parse_lbf_id("Foraging-grid-3s-8x8-2p-2f-coop-v3").unwrap();
        assert!(c.grid_observation && c.force_coop);
        assert_eq!(c.sight, 3);
        assert_eq!(parse_lbf_id("Foraging-grid-8x8-2p-2f-v3").unwrap().sight, 8);
        assert!(parse_lbf_id("Foraging-grid-8s-8x8-2p-2f-v3").is_err());
    }

    #[test]
    fn unknown_ids_are_refused_with_the_pattern() {
        for id in [
            "Foraging-20x20-2p-2f-v3",
            "Foraging-8x9-2p-2f-v3",
            "Foraging-8x8-1p-2f-v3",
            "Foraging-8x8-2p-5f-v3",
            "Foraging-3s-8x8-2p-2f-v3",
            "Foraging-8x8-2p-2f-v2",
            "Foraging-08x08-2p-2f-v3",
            "Foraging-8x8-2p-2f-ind-v3",
            "rware-tiny-2ag-v2",
            "",
        ] {
            let err = parse_lbf_id(id).unwrap_err();
            assert!(err.to_string().contains("Foraging[-2s]-{s}x{s}"), "{err}");
        }
    }
}
