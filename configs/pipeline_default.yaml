# Defaults of `d2hc run` (pipeline/config.py, RunConfig): every field, one comment each.
# Pass a partial copy with --config FILE, or single values with --set section.key=value.
# Unknown keys are an error. Changing a value of scene, model, filter, ground, tile, fuse,
# merge, dsm or ortho changes that stage's fingerprint: resuming an earlier run then needs
# --restart-from.

scene:
  # Longest image side the network sees, px (resize, never up, then crop); auto = the files'
  # size up to 768 px (the size the network is trained for; 4000x3000 photos are read at
  # 768x576, and the run's log says so); null = the files' size, however large.
  max_size_px: auto
  # Width and height are cropped to multiples of this (the network needs 4).
  size_multiple: 4
  # The CRS the scene's coordinates are in ("EPSG:32632" or WKT; projected, metres, Z up):
  # products are then in its XY; null = a local ground frame from the cameras.
  crs: null
  # COLMAP scenes: each view's depth range is its sparse points' 1st-99th percentile depths
  # widened by this share (low x (1 - margin), high x (1 + margin); COLMAP's own is 0.25).
  # Narrower: finer depth steps for the same num_depths; depths outside the range are lost.
  depth_range_margin: 0.1

model:
  # network (DH-RMVSNet) or planesweep (classical ZNCC plane sweep, needs no weights).
  estimator: network
  # Weights file (ours or the authors' released layout); null = model/weights/d2hc_aerial.pt.
  checkpoint: null
  depth:
    # Number of depth hypotheses D per view, or auto: per view, enough that one step moves a
    # source pixel by about pixels_per_step along its epipolar line (D follows the image size
    # and the depth range), between 32 and max_depths.
    num_depths: 128
    # depth (uniform steps in depth) or inverse_depth (uniform in 1/depth, the paper's test setting).
    spacing: inverse_depth
    # With num_depths auto: the epipolar shift of one step, in source pixels,
    pixels_per_step: 1.0
    # and the most hypotheses a view gets (time grows with D; memory does not).
    max_depths: 512
  # Source views per reference view (its best-ranked neighbours in the pair list).
  num_source_views: 4
  # Network: probability = softmax mass of the winner and this many hypotheses on each side
  # (0 = the winner's own probability, as in the paper; 1 measured better, model/weights/README.md).
  prob_radius: 1
  # Network: none (the winner's depth, the paper), local_mean (probability-weighted mean depth
  # of the hypotheses within prob_radius of the winner; needs prob_radius >= 1) or parabola
  # (vertex of the parabola through the logits at the winner and its two neighbours).
  refinement: parabola
  # auto (CUDA when present), cpu or cuda.
  device: auto
  # Network: the convolutions' precision: auto (bf16 on CPUs with AMX / AVX-512-bf16 and on CUDA
  # GPUs with native bf16, fp16 on CUDA 7.x, fp32 elsewhere and when the step runs eagerly),
  # fp32, bf16 or fp16 (CUDA only). Cost, gate, LSTM state, logits and refinement stay fp32.
  precision: auto
  # Network: compile the depth step with torch.compile (inductor; needs a C++ compiler on CPUs),
  # once per process and image size; false (or a failed compile, logged) runs it eagerly.
  # With both defaults a view takes 1/5 of the fp32 eager time on a 2-core AVX-512-bf16 CPU
  # (README, "Fast inference").
  compile: true
  # torch intra-op threads per process; 0 = the cores of the worker (all cores outside Dask).
  torch_threads: 0
  # Plane-sweep estimator (model/planesweep.py; used when estimator = planesweep).
  planesweep:
    # Side of the square matching window in pixels (odd).
    window_px: 7
    # Combine source-view scores by their mean, or by the mean of the best_k best.
    aggregation: best_k
    # Views kept by aggregation = best_k (all usable views when fewer).
    best_k: 2
    # Match Rec. 601 luma (true) or RGB pooled (false).
    grayscale: true
    # Share of the window that must land inside a source view for it to vote.
    min_inside_fraction: 1.0
    # Windows whose intensity std is below this (in units of the image std) score 0.
    min_window_std: 0.01
    # Softmax temperature on the aggregated ZNCC (in [-1, 1]).
    temperature: 0.05
    # winner (softmax probability of the winning hypothesis) or shift (mass within a pixel radius).
    confidence: shift
    # Radius (source pixels) of confidence = shift.
    confidence_radius_px: 1.0
    # Hypotheses on each side of the winner confidence = shift looks at, at most.
    confidence_max_steps: 8
    # none (winner-take-all depth) or parabola (sub-plane depth from the scores around the winner).
    refinement: none
  # Network: single (the paper's one sweep at the input size), coarse_to_fine (the sweep on
  # the views halved, then a narrow pass at the input size: 2.8x faster at 768x576, within
  # 0.25% 0.009 lower; README, "Coarse to fine"), or auto: coarse_to_fine for views whose
  # longest side is at least 2 x coarse_to_fine.coarse_size_px (768x576 and up).
  passes: single
  coarse_to_fine:
    # Depths the narrow pass tests per pixel around the upsampled coarse depth,
    num_hypotheses: 8
    # spaced this share of the coarse sweep's step in inverse depth (the weights are trained
    # for 8 at 0.5).
    step_ratio: 0.5
    # The coarse sweep runs on the views halved as often as their longest side stays >= this.
    coarse_size_px: 384
  # Weights of the narrow pass; null = model/weights/d2hc_aerial_narrow.pt.
  narrow_checkpoint: null

filter:
  # Multi-view consistency check: dynamic (the paper), levels (the authors' code) or fixed.
  check: dynamic
  # Drop pixels whose probability is below this (phi).
  prob_thresh: 0.4
  # Weight of the relative depth error against the pixel error in c_ij (lambda; unused while
  # dynamic_depth_steps is set). The defaults below are calibrated for aerial blocks on held-out
  # surveys (bench/filter_sweep.py); configs/filter_paper.yaml has the paper's (200, 1.8, none).
  dynamic_lambda: 200.0
  # Keep a pixel when C_geo = sum_j c_ij reaches this (tau; scaled as dynamic_tau_scaling says).
  dynamic_tau: 0.45
  # c_ij from which a neighbour counts as consistent (e^-1).
  dynamic_min_view_consistency: 0.36787944117144233
  # none: keep when C_geo >= tau (the paper); in_frame: a pixel inside the images of only m of
  # the N neighbours checked needs tau * max(m, 1) / N.
  dynamic_tau_scaling: in_frame
  # Levels 2..levels_max of the released check.
  levels_max: 10
  # Level i allows a reprojection error below i times this many pixels.
  levels_pixel_step_px: 0.25
  # Level i allows a relative depth error below i times this (1/1300).
  levels_rel_depth_step: 0.0007692307692307692
  # Fixed check: reprojection error below this many pixels.
  fixed_pixel_thresh_px: 1.0
  # Fixed check: relative depth error below this.
  fixed_rel_depth_thresh: 0.01
  # Fixed check: keep pixels consistent in at least this many neighbours.
  fixed_min_views: 3
  # Adaptive check (tolerances from each view's depth uncertainty, fusion/consistency.py):
  # tolerated relative depth disagreement, in the pixel's hypothesis steps at probability 1.
  adaptive_sigma_steps: 2.0
  # The tolerance grows as probability ** -this (0: probability unused).
  adaptive_prob_power: 0.5
  # A consistent neighbour also reprojects within this many pixels.
  adaptive_max_reproj_px: 1.0
  # A consistent neighbour counts min(1, parallax * tolerance / this); 0: each counts 1.
  adaptive_parallax_px: 0.0
  # Keep pixels whose consistent neighbours count at least this.
  adaptive_min_support: 1.0
  # Read a neighbour's depth at a reprojected point from the nearest pixel, or bilinear.
  sampling: bilinear
  # Bilinear sampling uses only the pixels within this relative depth of the point's own depth.
  sample_surface_rel_depth: 0.01
  # Neighbours (best-ranked first in the pair list) each view is checked against.
  num_neighbors: 10
  # Blank the neighbours' pixels whose probability is below prob_thresh before checking.
  mask_sources_by_prob: true
  # When set, lambda per view instead of dynamic_lambda: a relative depth error of this many
  # depth-hypothesis steps (at the view's median depth) costs as much as one pixel.
  dynamic_depth_steps: 4.0

ground:
  # Up axis of the ground frame: auto (plane through the camera centres), view_direction or image_up.
  up_method: auto

tile:
  # Tile side chosen so a tile's core holds about this many points (bounds fuse memory).
  target_points_per_tile: 2000000
  # Tile side in scene units; when set it replaces target_points_per_tile.
  tile_size_m: null
  # Views whose points come within this distance of a tile's core are read by that tile.
  halo_m: 0.0

fuse:
  # Average the points in cubes of this side (grid fixed in the ground frame); null = keep all.
  voxel_size_m: null
  # Per-point RGB from the images.
  colors: true
  # Per-point normals from the fused depth maps.
  normals: false
  # Per-point c_geo (float) and num_consistent (int) attributes.
  confidences: true

merge:
  # Name of the merged PLY inside the output folder (the LAZ / LAS cloud takes its stem).
  file_name: merged.ply
  # Merged clouds to write: ply (scene coordinates), laz / las (LAS 1.4, products' frame).
  formats: [ply, laz]

dsm:
  # Write OUT/dsm.tif (a Cloud-Optimized GeoTIFF) and, with ortho, OUT/ortho.tif on its grid.
  enabled: true
  # Cell side in metres; null = gsd_multiple x the views' median ground sample distance.
  cell_m: null
  # Cell side in ground sample distances when cell_m is null.
  gsd_multiple: 2.0
  # A cell's height: this percentile of its fused points' heights (a robust top surface).
  percentile: 90.0
  # Holes of at most this many cells are filled by interpolation; larger ones stay nodata.
  fill_max_cells: 64

ortho:
  # Relative depth agreement |d - z| <= tol * z for a view's filtered depth to see a cell.
  depth_tolerance: 0.01
  # Share of the bilinear weight the agreeing depth taps must carry for the view to see it.
  min_surface_weight: 0.25
  # Pixels over which a view's weight ramps up from its image and depth-mask borders (0: off).
  feather_px: 16.0
  # Exponent of cos(angle from up) in a view's weight: larger prefers nadir views more.
  nadir_power: 2.0
  # Exponent of f / z (pixels per metre) in a view's weight: larger prefers finer views more.
  resolution_power: 1.0
  # Power on the whole weight before the blend: larger lets the best view dominate more.
  sharpness: 4.0
  # Estimate and divide out a gain per view and colour channel (once for the whole scene).
  exposure_correction: true
  # Most rounds of the gain estimate.
  exposure_iterations: 20
  # At most this many DSM cells (an even subsample) estimate the gains.
  exposure_sample_cells: 262144
  # Cells coloured at once per view (bounds the temporaries).
  chunk_cells: 1048576
  # Write OUT/ortho.tif (RGBA COG on the DSM's grid).
  enabled: true

cluster:
  # Dask scheduler to connect to (tcp://host:8786); null = start a LocalCluster;
  # "synchronous" = run every task in the driver process, one after another.
  scheduler_address: null
  # Seconds to wait for the scheduler at scheduler_address before giving up.
  connect_timeout_s: 10.0
  # A tls:// scheduler (Dask's TLS is mutual): PEM file of the CA that signed its certificate,
  tls_ca_file: null
  # this client's PEM certificate (signed by a CA the scheduler trusts),
  tls_cert_file: null
  # and the private key of that certificate (PEM).
  tls_key_file: null
  # LocalCluster worker processes; 0 = sized to the machine (cores, and memory / 3 GB).
  n_workers: 0
  # Tasks a LocalCluster worker runs at once.
  threads_per_worker: 1
  # With adapt_max: the LocalCluster grows and shrinks between these worker counts.
  adapt_min: null
  # Upper worker count of adaptive scaling.
  adapt_max: null
  # Memory limit per LocalCluster worker ("auto", "4GB", ...).
  memory_limit: auto
  # Interface the LocalCluster's scheduler and workers listen on ("0.0.0.0" opens them to the
  # network).
  host: 127.0.0.1
  # Where the LocalCluster serves its dashboard (":0" = any free port on `host`; "0.0.0.0:8787"
  # opens it to the network); null = no dashboard.
  dashboard_address: "127.0.0.1:8787"
  # Inference tasks ask for the Dask resource GPU=1 (workers started with --resources GPU=1).
  use_gpu: false
  # Views per infer task (a worker reads the task's next view while it infers the current
  # one); auto: tasks of about task_target_s by the start-up estimate of a view's time, 2 to 64
  # views, few enough for 4 tasks per task slot.
  infer_views_per_task: auto
  # Views per filter task; auto: as for infer, by the filter's time per view (at least 4).
  filter_views_per_task: auto
  # About how long an auto-sized task lasts, seconds (each Dask task costs the scheduler and
  # the driver milliseconds of CPU).
  task_target_s: 2.0
  # Tiles per fuse task (neighbours in the plan): a task reads and back-projects each of its
  # tiles' views once, however many of its tiles the view feeds.
  fuse_tiles_per_task: 4
  # Dask retries of a task that raised (per-view errors are recorded, not raised).
  task_retries: 1
  # When resuming, check the chunks of views marked done and redo damaged ones.
  verify_on_resume: true
  # What that check reads back: recent (one listing finds every done view's chunks, which
  # must be non-empty; only views marked done within verify_recent_s of the run's last
  # marker, the only ones a machine crash can leave unwritten, are read and checksummed) or
  # all (every done view is read back: after a disk fault).
  verify_read_back: recent
  # The window of recent, seconds before the run's last done marker; auto: what a crash can
  # have cost the run folder: 0 where this host has not restarted since the last marker (a
  # killed process loses nothing it wrote) or on object storage, the kernel's writeback
  # delay (vm.dirty_expire_centisecs + vm.dirty_writeback_centisecs) + 30 s where it has,
  # 120 s on a network file system.
  verify_recent_s: auto
  # Memory (MB) a dsm or ortho mosaic task works in: the DSM, hillshade, orthophoto and
  # coverage are written window by window within it, however large the raster (plus one
  # decoded tile block; bench/mosaic_memory.py measures it).
  mosaic_memory_mb: 512
