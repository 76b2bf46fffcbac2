//! The four HIL-RM tasks' specs, one file each (simhost's `tasks` holds their physics).

pub mod arrange_boxes;
pub mod open_cabinet;
pub mod pick_cube;
pub mod straighten_rope;
