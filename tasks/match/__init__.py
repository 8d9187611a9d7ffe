"""ConstrainedMatch: tie points matched only between features under the same label.

- `keypoint_labels`: the class under each keypoint.
- `match_pair`: brute-force nearest neighbours with Lowe's ratio test (and, by default, COLMAP's
  mutual cross-check), unconstrained and label-constrained from one exact distance matrix: a
  constrained keypoint is compared only with the keypoints of the other image that carry the same
  label, and the ratio test is taken among those. Label 0 (unlabeled) only matches label 0, and
  `--unmatched-classes` (sky: at infinity, it matches any photo facing the same way) nothing.
- `colmap_match_all`: the same sets from COLMAP's own matcher (SIFT, ratio scope "all").
- The stage verifies both sets into COLMAP databases (`tasks.match.verification`): with ratio scope
  "all" the constrained set is a subset of the unconstrained one, so the unconstrained set is
  verified, as plain COLMAP verifies its matches, and the constrained set keeps each pair's model
  where it accepts most of the pair's constrained matches, its inliers those among them
  (`verify_subset`; other pairs are verified on their own); with ratio scope "label" each set is
  verified on its own.

The pure core is `tasks.match.matching`, the Luigi task and its folder's readers
`tasks.match.stage`, the COLMAP side `tasks.match.verification`; this package names what the
other stages take from them.
"""
from tasks.match.matching import ignoring, keypoint_labels, match_all, match_descriptors, match_pair, resolved_matcher
from tasks.match.stage import (ConstrainedMatch, database_path, matching_inputs, matching_summary, read_matches,
                               read_pairs, within)

__all__ = ["ConstrainedMatch", "database_path", "ignoring", "keypoint_labels", "match_all", "match_descriptors",
           "match_pair", "matching_inputs", "matching_summary", "read_matches", "read_pairs", "resolved_matcher",
           "within"]
