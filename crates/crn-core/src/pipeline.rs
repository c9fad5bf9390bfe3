//! The engine: runs the stages of one frame over the planned arena.
