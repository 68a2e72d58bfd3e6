"""Body models behind one interface (:class:`LBSBodyModel`): Anny (default, shipped) and SMPL-H."""
from hoitg.model.body.lbs import LBSBodyModel, load_body_model  # noqa: F401
