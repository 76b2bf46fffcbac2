//! The methods, one file each, and the registry that names them: GAINS (the paper's method)
//! and the baselines of its "Baselines Implementation" appendix. Each file says only how its
//! method differs from the shared update in [`crate::sac`] by implementing
//! [`crate::sac::Algorithm`]; the ablations are GAINS's `[ablation]` switches (gains.rs).
//! Adding a method: one file here and one line in `registry!` below (agents/README.md).

pub mod awac;
pub mod gains;
pub mod hil_serl;
pub mod ibrl;
pub mod rlif;
pub mod sirius;

use serde::{Deserialize, Serialize};

use crate::sac::Algorithm;

/// Generates [`Method`] (the config's `method = "..."`), its names and its [`Algorithm`].
macro_rules! registry {
    ($($(#[$attr:meta])* $variant:ident = $name:literal => $imp:expr,)*) => {
        /// Which learner runs (`method = "..."` in a run's `[agent]` table).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
        pub enum Method {
            $($(#[$attr])* #[serde(rename = $name)] $variant,)*
        }

        impl Method {
            /// Every method, in the registry's order.
            pub const ALL: &[Method] = &[$(Method::$variant),*];

            pub fn as_str(self) -> &'static str {
                match self {
                    $(Method::$variant => $name,)*
                }
            }

            /// The method's hooks into the shared update.
            pub fn algorithm(self) -> &'static dyn Algorithm {
                match self {
                    $(Method::$variant => &$imp,)*
                }
            }
        }
    };
}

registry! {
    #[default]
    Gains = "gains" => gains::Gains,
    HilSerl = "hil-serl" => hil_serl::HilSerl,
    Rlif = "rlif" => rlif::Rlif,
    Awac = "awac" => awac::Awac,
    Sirius = "sirius" => sirius::Sirius,
    Ibrl = "ibrl" => ibrl::Ibrl,
}

impl std::str::FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Method::ALL
            .iter()
            .copied()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Method::ALL.iter().map(|m| m.as_str()).collect();
                format!(
                    "unknown method `{s}` (expected one of: {})",
                    names.join(", ")
                )
            })
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
