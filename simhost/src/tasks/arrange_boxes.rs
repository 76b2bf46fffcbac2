//! Not yet built: being written.

use crate::sim::{Sim, SimError};
use crate::task::Task;

pub fn build() -> Result<(Sim, Box<dyn Task>), SimError> {
    Err(SimError::NotBuilt("arrange-boxes"))
}
