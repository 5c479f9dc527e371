import numpy as np
import pandas as pd
import pytest

from sb3_hip3 import plots

matplotlib_image = pytest.importorskip("matplotlib.image")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def read_png(path) -> np.ndarray:
    assert path.read_bytes()[:8] == PNG_MAGIC
    return matplotlib_image.imread(path)


def assert_only(folder, *names) -> None:
    # No temporary file of the atomic write is left behind.
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)


def test_pareto_front(tmp_path):
    rng = np.random.default_rng(0)
    objectives = rng.uniform(0, 1, size=(30, 2))
    path = plots.plot_pareto_front(
        objectives,
        tmp_path / "front.png",
        reference_vectors=[[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]],
        labels=[f"p{i}" for i in range(30)],
        title="pool",
    )
    assert path == tmp_path / "front.png"
    image = read_png(path)
    assert image.shape[:2] == (round(4.8 * plots.DPI), round(6.4 * plots.DPI))
    assert image.std() > 0  # something was drawn
    # A given mask, and raw objectives with a negative model return.
    mask = np.zeros(30, dtype=bool)
    mask[:3] = True
    plots.plot_pareto_front(objectives * [300, 50] - [100, 0], tmp_path / "raw.png", non_dominated=mask)
    read_png(tmp_path / "raw.png")
    assert_only(tmp_path, "front.png", "raw.png")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"objectives": np.zeros((4, 3))},
        {"objectives": np.zeros((0, 2))},
        {"objectives": [[0.0, np.nan]]},
        {"non_dominated": np.ones(3, dtype=bool)},
        {"non_dominated": np.ones(4)},
        {"reference_vectors": [0.5, 0.5]},
        {"reference_vectors": [[0.0, 0.0]]},
        {"labels": ["a"]},
    ],
)
def test_pareto_front_bad_input(tmp_path, kwargs):
    kwargs = {"objectives": np.ones((4, 2)), **kwargs}
    with pytest.raises(ValueError):
        plots.plot_pareto_front(path=tmp_path / "x.png", **kwargs)
    assert_only(tmp_path)


def test_learning_curves(tmp_path):
    steps = np.arange(0, 1000, 100)
    seeds = pd.DataFrame(
        [{"online_steps": s, "normalized_score": s / 10 + seed, "seed": seed} for seed in range(3) for s in steps]
    )
    one_run = pd.DataFrame({"online_steps": steps, "normalized_score": steps / 20})
    curves = {"HiP3": seeds, "SAC": one_run, "MBPO": (steps, np.stack([steps / 30, steps / 25]))}
    path = plots.plot_learning_curves(curves, tmp_path / "curves.png", title="hopper")
    image = read_png(path)
    assert image.shape[:2] == (round(4.8 * plots.DPI), round(6.4 * plots.DPI))
    plots.plot_learning_curves({"a": (steps, steps)}, tmp_path / "one.png", x="steps", y="return")
    assert_only(tmp_path, "curves.png", "one.png")


def test_learning_curve_stats():
    frame = pd.DataFrame({"online_steps": [0, 0, 10, 10], "normalized_score": [1.0, 3.0, 2.0, 2.0], "seed": [0, 1, 0, 1]})
    steps, mean, std = plots._curve_stats(frame, "online_steps", "normalized_score", "m")
    np.testing.assert_allclose(steps, [0, 10])
    np.testing.assert_allclose(mean, [2.0, 2.0])
    np.testing.assert_allclose(std, [np.sqrt(2.0), 0.0])


@pytest.mark.parametrize(
    "curves",
    [
        {},
        {"a": pd.DataFrame({"online_steps": [0], "score": [1.0]})},
        {"a": pd.DataFrame({"online_steps": [], "normalized_score": []})},
        {"a": (np.arange(3), np.arange(4))},
        {"a": (np.zeros((2, 2)), np.zeros((2, 2)))},
        {"a": np.arange(3)},
    ],
)
def test_learning_curves_bad_input(tmp_path, curves):
    with pytest.raises(ValueError):
        plots.plot_learning_curves(curves, tmp_path / "x.png")
    assert_only(tmp_path)


def test_bandit_heatmap(tmp_path):
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(5000, 4))
    probabilities = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    path = plots.plot_bandit_heatmap(
        probabilities, tmp_path / "heat.png", steps=np.arange(5000) * 2 + 100, policy_labels=list("abcd"), max_columns=300
    )
    image = read_png(path)
    assert image.shape[1] == round(8.0 * plots.DPI)
    plots.plot_bandit_heatmap(probabilities[:7, :1] * 0 + 1, tmp_path / "small.png")
    read_png(tmp_path / "small.png")
    assert_only(tmp_path, "heat.png", "small.png")


def test_heatmap_binning_averages_time():
    probabilities = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    binned, edges = plots._bin_columns(probabilities, np.arange(5.0) * 10, max_columns=2)
    # Rows 0-1 (first bin, rounding 2.5 -> 2) and rows 2-4 (second bin).
    np.testing.assert_allclose(binned, [[0.5, 0.5], [2 / 3, 1 / 3]])
    np.testing.assert_allclose(edges, [0.0, 20.0, 50.0])
    unbinned, _ = plots._bin_columns(probabilities, np.arange(5.0), max_columns=2000)
    np.testing.assert_allclose(unbinned, probabilities)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"probabilities": np.zeros(4)},
        {"probabilities": np.zeros((0, 3))},
        {"probabilities": np.full((4, 3), 1.5)},
        {"steps": np.arange(5)},
        {"steps": [0, 1, 1, 2]},
        {"policy_labels": ["a", "b"]},
        {"max_columns": 0},
    ],
)
def test_bandit_heatmap_bad_input(tmp_path, kwargs):
    kwargs = {"probabilities": np.full((4, 3), 1 / 3), **kwargs}
    with pytest.raises(ValueError):
        plots.plot_bandit_heatmap(path=tmp_path / "x.png", **kwargs)
    assert_only(tmp_path)


def test_missing_matplotlib_names_the_extra(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    with pytest.raises(ImportError, match=r"pip install sb3_hip3\[extra\]"):
        plots.plot_learning_curves({"a": ([0, 1], [0, 1])}, tmp_path / "x.png")


def legend_texts(figure) -> list[str]:
    return [text.get_text() for text in figure.axes[0].get_legend().get_texts()]


def test_pareto_front_colours_policies_by_vector_and_names_only_what_is_drawn():
    vectors = [[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]]
    # Three non-dominated points, one per vector: no "dominated" entry in the legend.
    front_only = plots.pareto_front_figure([[1.0, 0.1], [0.5, 0.5], [0.1, 1.0]], reference_vectors=vectors, groups=[0, 1, 2])
    texts = legend_texts(front_only)
    assert texts[0] == "non-dominated (3)" and not any(text.startswith("dominated") for text in texts)
    assert texts[1:] == ["v1 = (0.90, 0.10)", "v2 = (0.50, 0.50)", "v3 = (0.10, 0.90)"]
    # Vector labels live in the legend, not on the rays: no text on the axes at all.
    assert len(front_only.axes[0].texts) == 0
    # A large pool: 100 policies of 5 vectors, dominated ones counted, the legend moved outside the axes.
    rng = np.random.default_rng(0)
    many = plots.pareto_front_figure(
        rng.uniform(0, 1, (100, 2)), reference_vectors=rng.uniform(0.1, 1, (5, 2)), groups=np.repeat(np.arange(5), 20)
    )
    texts = legend_texts(many)
    assert any(text.startswith("dominated (") for text in texts) and len(texts) == 7
    assert many.axes[0].get_legend().get_bbox_to_anchor().x0 > many.axes[0].bbox.x1 - 1
    with pytest.raises(ValueError, match="groups"):
        plots.pareto_front_figure([[0.0, 1.0]], reference_vectors=vectors, groups=[3])
