//! `metafly bench`: throughput and latency measurements that print their figures.
