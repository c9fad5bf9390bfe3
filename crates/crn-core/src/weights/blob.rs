//! Weight blob format (see docs/blob-format.md). Owned by the weights work item.
