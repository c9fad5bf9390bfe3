//! Stages in the order of the paper's figure: radar → camera → rvt → pool.
