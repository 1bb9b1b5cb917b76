# quick: the default preset. Minutes on two CPU cores.
# Every value can be overridden on the command line: --set section.key=value
preset: quick
seed: 0
device: auto          # auto | cpu | cuda | cuda:N
threads: 0            # torch intra-op threads; 0 = all cores available to the process (training: minus its DataLoader workers)

synth:                # D_syn(P): shapes from primitives
  num_shapes: 256     # shapes in a generated dataset (autosynth generate default)
  points: 1024        # points per shape
  union: fast         # fast (merge meshes, the paper's) | boolean (manifold3d)
  normals: false
  workers: 1          # generation processes
  space: null         # path to a search-space YAML (label -> magnitude); null = built-in table
  gallery_shapes: 16  # shapes drawn by `autosynth show` and `generate --gallery`

target:               # D_tgt from one real object
  path: data:stanford_bunny/bun_zipper.ply
  rotations: 100
  points: 256
  seed: 0            # seed of the rotations and point sampling (the same for every trial)

surrogate:            # DGCNN autoencoder
  points: 256         # points per cloud in and out (paper: 1024)
  k: 10
  widths: [32, 32, 64]
  embedding: 128
  latent: 32
  decoder: [256, 256]
  dynamic: true       # recompute the kNN graph in feature space per EdgeConv (DGCNN)

fitness:              # one trial
  num_shapes: 512     # shapes in D_syn per trial
  iterations: 500     # Adam steps per training (paper: 20000); two trainings per trial (repeats), see score
  batch_size: 8
  lr: 0.001
  log_every: 25       # training-curve resolution (iterations per point)
  eval_batch: 25      # clouds per forward pass when scoring
  train_eval_shapes: 32  # D_syn shapes also scored after training (train_fitness); 0 = skip
  crn: false          # common random numbers: D_syn, initial weights and batches of every trial from the search seed
  ema: 0.0            # > 0: score an exponential moving average of the weights with this decay (0 = last weights)
  tail: 3             # the fitness is the mean of this many scores: the last iteration's and every tail_every before it
                      # (here 300, 400, 500; docs/results.md "The fitness: does it rank")
  tail_every: 100     # iterations between the scores averaged by tail
  lr_schedule: constant  # constant | cosine (decay to lr * lr_final at fitness.iterations; not with search.rungs)
  lr_final: 0.0       # cosine only: the last step's rate as a fraction of lr
  repeats: 2          # independent trainings (own D_syn, weights, batches) per trial; the fitness is their mean
  holdout: 128        # shapes of the policy held out of training, scored beside D_tgt (target_at / holdout_at)
  score: relative     # target (D_tgt Chamfer x1e3, the paper's) | relative (D_tgt / held-out Chamfer; needs holdout)
                      # | holdout (the held-out Chamfer alone: a control, never a default) | registration (eq. 1, below).
                      # relative is the one definition whose Spearman with the cpu metric's AR is below 0 on both
                      # datasets over 25 training sets (docs/results.md "Table 4"; it does not replicate on the last 8); seed to seed 0.98
  registration:       # fitness.score: registration (eq. 1): fitness.iterations steps of registration.<net> on D_syn(P)
    net: bpnet        # the network trained (its registration.<net> section, registration.train's batch / lr)
    views: 64         # partial views of the target object scored (target.seed: the same for every trial)
    max_error_deg: 30.0  # score: mean of min(rotation error, this) / this over the views (lower is better)
    workers: 0        # pair-making processes per trial (0: in the trial's process)

search:               # Algorithm 1
  strategy: evolution # evolution | random | full-range
  population: 4     # k: individuals in the population (>= 2)
  trials: 8         # M: individuals evaluated in all, initial population included (make demo: about 2.5 min)
  removal: loser      # loser (Algorithm 1) | worst | oldest (regularized evolution)
  reevaluate: false   # true: re-evaluate both contestants of each tournament (noisy fitness)
  rungs: null        # multi-fidelity: ascending fitness.iterations budgets, e.g. [500, 2000, 8000]; null = one
  eta: 3             # rungs: promote the best 1/eta of those told at a rung (asynchronous successive halving)
  executor: local     # serial | local | ray
  workers: 2          # trials run at once (local processes or Ray tasks)
  ray_address: null   # auto | HOST:PORT of a Ray cluster; null starts a local Ray instance
  ray_resources:      # what each Ray trial task reserves on the cluster (ray.remote options)
    num_cpus: 1.0     # CPUs per trial (threads: 0 gives the trial this many torch threads)
    num_gpus: 0.0     # GPUs per trial (1.0 on a GPU cluster: the trial's device auto picks it)
    memory: null      # bytes of memory per trial, null = no reservation
    resources: {}     # custom resources per trial, e.g. {big_node: 1}
  retries: 1          # extra attempts for a trial that raises, returns NaN or whose worker dies
  fitness: "autosynth.fitness:run_trial"  # module:function (policy, target, config, seed) -> dict with 'fitness'
  gallery: 8        # shapes of the best policy in gallery.png (0 = none)
  toy:                # settings of the toy fitness tests.support.toy:fitness (tests, benchmarks)
    work: 0           # chained SHA-256 rounds per trial (about 1e6 per second on one core)
    optimum: null     # 11 labels where the toy loss is 0; null = built-in
    noise: 0.0        # std of seeded Gaussian noise added to the toy loss
    fault: none       # none | raise | nan | kill: fault injected for tests
    fault_rate: 0.0   # fraction of (policy, seed) pairs that fault
    fidelity: 0.0     # size of a per-policy bias fading as 1/sqrt(fitness.iterations) (multi-fidelity tests)

registration:         # pairs, BPNet, IDAM; sizes in the README's registration section
  pairs:              # one pair = full model cloud + rendered partial view + pose
    source_points: 256
    target_points: 192
    image_size: 320       # depth image width = height, pixels
    fov_deg: 50.0         # horizontal field of view
    object_size: [0.05, 0.3]  # object diameter range, metres (BOP objects)
    image_fill: [0.3, 0.6]    # projected diameter / image width
    max_rotation_deg: 180.0   # 180 = uniform on SO(3): BOP poses are arbitrary
    voxel: 0.08           # voxel downsampling, fraction of the object radius
    source_dense: 1024     # surface samples before downsampling the source
    noise_std: 0.0        # Gaussian sensor noise on target points, metres
    outlier_ratio: 0.0    # fraction of target points replaced by outliers
    min_visible: 32       # fewest visible pixels; otherwise the view is redrawn
    min_visib_fract: 0.1  # BOP training splits (bop:...): instances at least this visible
    # the sensor of the evaluation scenes (geometry.sensor, eval.render's keys; docs/sensor.md); 0 = off
    noise_std_mm: 0.0     # depth noise std at 1 m, grows with z^2
    edge_dropout: 0.0     # probability of losing a pixel at a depth discontinuity
    dropout: 0.0          # probability of losing any pixel
    depth_scale: 0.0      # depth quantisation step, mm (0 = none)
    occluders: 0          # random boxes between the camera and the object
    mask_error_px: 0      # object mask grown or shrunk by up to this many pixels
  bpnet:
    k: 10
    widths: [32, 32, 64, 128]
    embedding: 128
    heads: 4
    ff: 256
    lam: 0.5              # Sinkhorn temperature
    dustbin: 0.01         # dustbin score
    sinkhorn_iters: 20
    match_radius: 0.08     # label radius, normalised frame (fraction of the source extent)
    min_confidence: 0.02  # matches kept for the pose
    icp_refine: true      # refine the pose with Open3D ICP in register()
    icp_distance: 0.1     # ICP correspondence distance, fraction of the source radius
    features: fpfh_dense  # xyz (the paper's: coordinates) | fpfh (FPFH of the network's points + edge length) | fpfh_dense (FPFH of the dense clouds, residual FPFH score)
    fpfh_radius: [0.12, 0.3]  # FPFH normal / feature radius: fpfh: normalised frame; fpfh_dense: x object radius
    pose: ransac          # svd (weighted Procrustes on the matches, the paper's) | ransac (robust fit)
    ransac_distance: 0.1  # pose: ransac: inlier distance, normalised frame
    ransac_iterations: 20000  # pose: ransac: most hypotheses
    context: true         # cross-attention between the clouds (BPNet's); false = embeddings from kNN patches only
    learned: fpfh_metric  # fpfh_metric (a per-point learned metric on the dense FPFH: what transfers from D_syn, docs/results.md learned_metric) | dgcnn (DGCNN [+ attention] residual on the FPFH, BPNet's) | metric_dgcnn (BPNet's network refining the metric: exactly the metric untrained; train --init METRIC_RUN)
    metric_hidden: 64     # hidden width of the fpfh_metric residual MLP
    fpfh_scales: [1.0, 2.0]  # fpfh_metric: histograms the metric reads, both radii x each scale (base first; [1.0] = the base only); the untrained metric returns the base (docs/results.md fpfh_scales)
  idam:
    features: fpfh        # gnn | fpfh
    k: 8
    embedding: 32
    gnn_layers: 4
    iterations: 3
    keep_ratio: 0.1667    # hard point elimination keeps this fraction
    match_radius: 0.08
    fpfh_radius: [0.1, 0.2]
    icp_refine: true
    icp_distance: 0.1
  train:
    num_shapes: 256      # meshes taken from --data
    iterations: 200       # training steps (make demo: BPNet about 1.7 min; `cpu`: 1000)
    batch_size: 8
    lr: 0.001
    weight_decay: 0.0001
    val_pairs: 32
    val_every: 100
    val_fraction: 0.1     # meshes held out for validation (when >= 5)
    val_data: null   # checkpoint choice on BOP-format scenes of other objects (a mesh / BOP models folder, rendered
                  # into RUN/val_scenes, or bop:ROOT/DATASET/SPLIT); null = on held-out training-data pairs
    val_instances: 64     # validation-scene instances scored (seeded subset)
    val_scenes: 3         # val_data scenes rendered ...
    val_images: 4         # ... with this many images each
    checkpoint_every: 50
    log_every: 10
    workers: 2            # DataLoader processes making pairs (2 on two cores: steady 1.64x the steps/s of 1, same weights; benchmarks/bench_train_workers.py)
    ema: 0.0              # > 0: validate and save the moving average of the weights with this decay (0 = the trained weights)

eval:                 # BOP evaluation; lengths relative to the object diameter d
  max_instances: 40      # target instances scored by `evaluate` (0 = all)
  workers: 0            # methods registered at once in worker processes (0 = one per core; 1 = in this process)
  model_points: 1024     # source cloud: points sampled on the model surface
  observed_points: 1024  # target cloud: at most this many observed points (seeded subset)
  targets: auto         # auto (test_targets_bop19.json if present, else all) | bop19 | all
  masks: file          # visible masks: file (mask_visib/ PNGs, as BOP ships) | render (from GT poses + models, BOP z-buffer test, 15 mm)
  vsd_delta_mm: 15.0    # VSD visibility tolerance (BOP'19)
  icp:                  # Open3D point-to-point ICP from the centroid-aligned identity
    icp_distance: 0.1   # max correspondence distance, x d
    icp_iterations: 50
  fgr:                  # FPFH + Fast Global Registration, then ICP refinement
    voxel: 0.03         # downsampling voxel, x d
    feature_radius: 5.0 # FPFH radius, x voxel
    distance: 1.5       # correspondence distance, x voxel
    refine: true
  ransac:               # FPFH + RANSAC, then ICP refinement
    voxel: 0.03
    feature_radius: 5.0
    distance: 1.5
    ransac_iterations: 100000
    ransac_confidence: 0.999
    refine: true
    seed: 0
  teaser:               # TEASER++: FPFH + max clique + GNC-TLS; lengths x d
    voxel_ratio: 0.03     # down-sampling voxel and feature scale
    noise_ratio: 0.03     # noise bound beta
    max_correspondences: 500
    mutual: false         # false: every source point's nearest target FPFH (RANSAC's set); true: mutual
    max_cliques: 8        # clique searches when a clique is not rigid (mirror cliques; 1 = plain TEASER++)
    rigid_fraction: 0.8   # a clique is rigid when this fraction survives rotation + translation
    spacing_floor: 0.0    # voxel >= this x the source's point spacing (0: the voxel RANSAC uses)
    min_inliers: 5
    icp: true             # point-to-plane refinement (false = plain TEASER++)
    icp_ratio: 0.02       # ICP distance threshold
    min_score: 0.6        # min fraction of the target explained, else failed
    gnc_factor: 1.4
    diameter: null        # metres; null = estimated from the source
  super4pcs:            # Super4PCS; lengths x d
    overlap: 0.9          # estimated fraction of the target on the model
    delta_ratio: 0.02     # LCP / congruence tolerance
    sample_size: 400
    max_bases: 60
    min_lcp: 0.6          # min LCP, else failed
    icp: true
    verify_size: 200      # target points scoring each candidate
    min_bases: 10
    terminate_lcp: 0.95
    pair_search: auto     # pairs at a diagonal's length: auto | brute (all pairs) | grid (shell cells)
    diameter: null
  ppf:                  # Drost PPF voting + ICP; lengths x d
    dist_ratio: 0.05      # distance step and sampling voxel
    angle_bins: 30        # angle step 360/30 = 12 deg
    ref_fraction: 0.2     # scene reference points
    min_score: 0.6        # min fraction of the target explained, else failed
    icp: true
    refine_top: 3         # clusters refined by ICP
    max_model_points: 2000  # cap on the sampled model (M^2 pairs in the table)
    target_normals: auto  # auto | camera | outward
    cluster_angle_deg: 24.0
    cluster_ratio: 0.1
    icp_ratio: 0.03
    diameter: null
  ppf-opencv:           # OpenCV's PPF3DDetector + ICP (extra `opencv`); same steps as ppf
    dist_ratio: 0.05
    angle_bins: 30
    ref_fraction: 0.2
    min_score: 0.6
    icp: true
    refine_top: 3
    target_normals: auto
    cluster_ratio: 0.1
    icp_ratio: 0.03
    icp_iterations: 100   # OpenCV ICP: iterations, tolerance, rejection scale, pyramid levels
    icp_tolerance: 0.005
    icp_rejection_scale: 2.5
    icp_levels: 4
    diameter: null
  render:               # `autosynth render-bop`: scenes rendered from real object models
    objects: [data:bop_lmo/models, data:bop_tudl/models]
    scenes: 2
    images_per_scene: 4
    camera: auto        # auto (tudl for tudl, else lm) | lm | tudl
    image_scale: 1.0     # 0.5 = 320 x 240
    objects_per_scene: null   # null = every object of the folder
    occluders: 1          # random boxes among the objects
    table: true
    depth_scale: 0.1    # mm per depth PNG unit
    min_visib_fract: 0.1  # BOP'19 targets: instances at least this visible
    noise_std_mm: 1.0   # depth noise std at 1 m, grows with z^2
    edge_dropout: 0.5   # probability of losing a pixel at a depth discontinuity
    dropout: 0.0        # probability of losing any pixel

pipeline:             # end to end: autosynth pipeline
  ablations: false    # also train on no-feedback, full-range and designed sets (--ablations)
  designed: data:common_meshes   # mesh folder standing in for ModelNet40 (--designed)
  classical: [icp, fgr, ransac, teaser, super4pcs, ppf]  # baselines evaluated next to the networks
  render:             # default evaluation data: BOP scenes rendered from real object models
    lmo: data:bop_lmo/models
    tudl: data:bop_tudl/models
