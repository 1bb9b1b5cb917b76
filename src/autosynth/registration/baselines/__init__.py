"""Classical registration baselines: ICP / FGR / RANSAC through Open3D (`classical`),
TEASER++ (`teaser`), Super4PCS (`super4pcs`), PPF voting (`ppf`, and OpenCV's as
`ppf_opencv`), the parts they are composed of (`parts`: refinement, verification and
parameter checks) and the point-cloud kernels they share (`features`, gathering
`measure`, `clouds`, `procrustes`, `matching` and `icp`)."""
