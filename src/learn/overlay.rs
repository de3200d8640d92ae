//! Configuration overlays: the keys of a TOML table laid over a learner's
//! defaults, so a recipe file names only what it changes.
//!
//! Nested tables merge key by key (a recipe's `[ppo]` with one key keeps
//! every other key of the base's `ppo`, not the type's `Default`). Keys the
//! base leaves out (unset optional values) are inserted as given; every
//! unknown key is then refused by the configuration types'
//! `deny_unknown_fields`, naming it.

use serde::de::DeserializeOwned;
use serde::Serialize;

/// `base` with the keys of `over` replaced (see the module docs); the error
/// names the offending key.
pub fn overlay_table<T: Serialize + DeserializeOwned>(
    base: &T,
    over: toml::Table,
) -> Result<T, String> {
    fn merge(dst: &mut toml::Table, src: toml::Table) {
        for (k, v) in src {
            match (dst.get_mut(&k), v) {
                (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
                (Some(slot), v) => *slot = v,
                (None, v) => {
                    dst.insert(k, v);
                }
            }
        }
    }
    let mut table =
        toml::Table::try_from(base).map_err(|e| format!("serialising the defaults: {e}"))?;
    merge(&mut table, over);
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| e.message().to_string())
}

/// [`overlay_table`] of a TOML text.
pub fn overlay<T: Serialize + DeserializeOwned>(base: &T, text: &str) -> Result<T, String> {
    let over: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
    overlay_table(base, over)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::ppo::PpoConfig;
    use crate::learn::reptile::ReptileConfig;

    #[test]
    fn nested_keys_keep_the_base_and_unknown_keys_are_named() {
        let base = ReptileConfig::reptile_gail();
        let c: ReptileConfig = overlay(&base, "meta_step = 0.25\n[ppo]\nhistory = 8\n").unwrap();
        assert_eq!(c.meta_step, 0.25);
        assert_eq!(c.ppo.history, 8);
        // The rest of [ppo] is the base's inner schedule, not PpoConfig::default().
        assert_eq!(c.ppo.n_envs, base.ppo.n_envs);
        assert_eq!(c.gail.bc_steps, base.gail.bc_steps);
        let p: PpoConfig = overlay(&PpoConfig::fast(), "log_std_final = -2.0\n").unwrap();
        assert_eq!(p.log_std_final, Some(-2.0));
        let e = overlay(&base, "[ppo]\ngama = 0.9\n").unwrap_err();
        assert!(e.contains("gama"), "{e}");
        let e = overlay(&base, "meta_step = \"big\"\n").unwrap_err();
        assert!(e.contains("meta_step") || e.contains("invalid type"), "{e}");
    }
}
