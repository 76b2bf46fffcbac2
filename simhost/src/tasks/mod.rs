//! The four HIL-RM tasks, one file each.

pub mod arrange_boxes;
pub mod open_cabinet;
pub mod pick_cube;
pub mod straighten_rope;
