"""``"auto"``: the library's default estimator, chosen from the data it is fitted on."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from lightning_iswbc.data import has_field
from lightning_iswbc.estimators.base import FitContext, RatioEstimator
from lightning_iswbc.estimators.registry import make_estimator
from lightning_iswbc.functional.weights import rank_auc

__all__ = ["CONTINUOUS_DEFAULT", "DISCRETE_DEFAULT", "EPISODIC_DEFAULT", "LABEL_RATIO", "AutoEstimator", "LabelRatio"]

#: What ``"auto"`` fits for discrete targets (labels, discrete actions): the held-out selection
#: among the label ratio (``"labels"``), BC and the label ratio mixed half-and-half with NBCU,
#: whichever trains the best classifier of held-out trusted samples (:class:`~lightning_iswbc.estimators.HeldOutSelection`).
DISCRETE_DEFAULT = "select"
#: The label ratio the selection offers: the factorised label-channel ratio. It assumes that the
#: noise depends on the label only.
LABEL_RATIO = "factorised"
#: What it fits for continuous targets whose union marks episode starts (``is_init``): the
#: action-noise mixture with the outlier share chosen against its own noise, pooled over each
#: episode as far as the episode weights stand out, towards the episode's median where the median
#: stands for it, with small, quickly fitted heads. It models corruption as actions that do not
#: depend on the state. Chosen on the MuJoCo recipe's calibration cells (``docs/decisions.md``).
EPISODIC_DEFAULT = ("mixture@outlier=auto@pool_episodes=auto"
                    "@hidden_sizes=64x64@steps=300@refine_steps=500@batch_size=128@rounds=2@pool_stat=auto")
#: What it fits for continuous targets without episode starts: the cross-fitted conditional ratio.
CONTINUOUS_DEFAULT = "conditional"


#: The input-only ratio that the input-shift test fits (discrete targets).
INPUT_RATIO = "crossfit@use_target=false@early_stopping=true@calibrate=true"
#: The input-shift test fires when the held-out input-only discriminator ranks the trusted samples
#: above the supplementary ones this many standard errors beyond chance (``rank_auc``'s z).
SHIFT_Z = 3.0


class LabelRatio(RatioEstimator):
    """``"labels"``: the factorised label ratio, times the input ratio where the inputs differ.

    :data:`LABEL_RATIO` (``p_E(y|x) / p_U(y|x)``) assumes that trusted and supplementary inputs share
    one distribution. So a cross-fitted input-only discriminator (:data:`INPUT_RATIO`) is fitted too,
    and where its held-out logits rank the trusted samples above the supplementary ones beyond
    chance (``z > SHIFT_Z``; logged as ``disc/input_shift_auc``, ``disc/input_shift_z`` and
    ``disc/input_shift``, 1 or 0), its input ratio ``d_E(x) / d_U(x)`` is multiplied in: under
    covariate shift, or with supplementary rows from elsewhere, the weights then follow the trusted
    inputs. Discrete targets only.

    Example:
        >>> LabelRatio().name
        'labels'
    """

    name = "labels"

    def __init__(self) -> None:
        super().__init__()
        self.labels_: RatioEstimator | None = None
        self.input_ratio_: RatioEstimator | None = None

    def fit(self, ctx: FitContext) -> Tensor:
        if ctx.num_classes is None:
            raise ValueError("estimator='labels' is a ratio of label distributions: it needs discrete targets "
                             "(target_embedding='onehot'); for continuous targets use 'auto' or 'conditional'")  # fmt: skip
        if self.labels_ is None:
            self.labels_, self.input_ratio_ = make_estimator(LABEL_RATIO), make_estimator(INPUT_RATIO)
        assert self.input_ratio_ is not None
        log_w = self.labels_.fit(ctx)
        log_m = self.input_ratio_.fit(ctx)
        auc, z = rank_auc(log_m, ctx.union.is_expert.to(log_m.device))
        shift = float(z) > SHIFT_Z
        self.diagnostics = {**self.labels_.diagnostics, **self.input_ratio_.diagnostics,
                            "disc/input_shift_auc": float(auc), "disc/input_shift_z": float(z),
                            "disc/input_shift": float(shift)}  # fmt: skip
        if shift:
            log_w = log_w + log_m.to(log_w.device)
        self._fits += 1
        return log_w

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if self.labels_ is not None and self.input_ratio_ is not None:  # their fit counts seed their next fits
            state |= {"labels": self.labels_.state_dict(), "input_ratio": self.input_ratio_.state_dict()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "labels" in state:
            self.labels_, self.input_ratio_ = make_estimator(LABEL_RATIO), make_estimator(INPUT_RATIO)
            self.labels_.load_state_dict(state["labels"])
            self.input_ratio_.load_state_dict(state["input_ratio"])


class AutoEstimator(RatioEstimator):
    """The default: one of the estimators, picked by the data's kind when it is fitted.

    Discrete targets (the context's target embedding has classes) get :data:`DISCRETE_DEFAULT`: the
    user's own held-out trusted samples choose among the label ratio (:class:`LabelRatio`, with its
    input-shift test), BC and that ratio mixed half-and-half with NBCU. Continuous targets with episode starts in the union (field
    ``is_init``) get :data:`EPISODIC_DEFAULT`, other continuous targets :data:`CONTINUOUS_DEFAULT`:
    there no held-out criterion tried agreed with returns, and a trusted trajectory covers a narrow
    slice of the states by design, so their estimators divide the state ratio out or ignore it.
    The estimator it fitted is :attr:`selected_`; the diagnostics are its own plus
    ``disc/selected/<name>`` = 1.

    Example:
        >>> AutoEstimator().name
        'auto'
    """

    name = "auto"

    def __init__(self) -> None:
        super().__init__()
        self.selected_: RatioEstimator | None = None
        self._spec: str | None = None  # the option string selected_ was made from

    def choose(self, ctx: FitContext) -> str:
        """The option string of the estimator this data gets."""
        if ctx.num_classes is not None:
            return DISCRETE_DEFAULT
        return EPISODIC_DEFAULT if has_field(ctx.union, "is_init") else CONTINUOUS_DEFAULT

    def fit(self, ctx: FitContext) -> Tensor:
        spec = self.choose(ctx)
        if self.selected_ is None or self._spec != spec:
            self.selected_, self._spec = make_estimator(spec), spec
        log_w = self.selected_.fit(ctx)
        self.diagnostics = {f"disc/selected/{self.selected_.name}": 1.0, **self.selected_.diagnostics}
        self._fits += 1
        return log_w

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if self.selected_ is not None:
            state |= {"selected": self._spec, "inner": self.selected_.state_dict()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "selected" in state:
            self._spec = state["selected"]
            self.selected_ = make_estimator(self._spec)
            self.selected_.load_state_dict(state["inner"])
