"""semapp from Python: scenes as NumPy arrays, import, ground truth, prediction
with a trained run, the baselines and the metrics.

Every function raises ``semapp.SemappError`` with the library's own message
(the file, line or cell it is about) when its input is wrong.

    import semapp
    scene = semapp.read_scene("data/sdd13/stanford_coupa3")
    q = semapp.class_prior([semapp.read_scene(p) for p in train_dirs], scene)
    print(semapp.score(scene.occupancy, q, scene.cell_m))
"""

from ._semapp import (  # noqa: F401
    Predictor,
    Scene,
    SemappError,
    class_prior,
    ground_truth,
    import_map,
    kl,
    log_linear,
    paper_emd,
    read_scene,
    reverse_kl,
    scene_from_arrays,
    score,
    spatial_emd,
    uniform,
    __version__,
)
