"""The numpy estimators of the rotation and the KCR bound (imports only :mod:`..core`).

==========================  ==================================================
:mod:`.svd`                 :func:`svd_rotation`: the isotropic closed form
                            (appendix A.1)
:mod:`.renormalization`     :func:`renormalization`: Ohta-Kanatani (A.2)
:mod:`.fns`                 :func:`fns`: exact maximum likelihood (section 5)
:mod:`.kcr`                 :func:`kcr_bound`: the KCR lower bound (eq. 50)
:mod:`.pose`                :func:`pose_ml`: exact maximum-likelihood pose
                            r' = R r + t (Newton on SO(3), t eliminated)
:mod:`.similarity`          the similarity r' = s R r + t: :func:`umeyama_similarity`,
                            :func:`similarity_ml` (exact ML),
                            :func:`similarity_kcr_bound`
:mod:`.similarity_cost`     its cost in a centred, scaled frame, gradient,
                            information, observability checks
:mod:`.consensus`           RANSAC for point pairs with covariances:
                            minimal-sample hypotheses, Mahalanobis scoring,
                            the ML on the consensus (:class:`RansacParams`)
:mod:`.hypotheses`          their batched closed forms, refinement and
                            Mahalanobis distances (many models at once)
:mod:`.iteration`           the guards, anchors and second start shared by FNS
                            and renormalization
:mod:`.safeguarded_newton`  the safeguarded Newton loop (cap, line search,
                            trust) over a small problem protocol, used by
                            :mod:`.newton`, :mod:`.pose` and :mod:`.similarity`
:mod:`.newton`              the Newton step of J(R) on SO(3) (the fallback of
                            FNS and renormalization)
:mod:`.cost`                J(R) in its rotation form, gradient, information
:mod:`.quaternion_form`     eq. (13)-(19) in the frame of an anchor rotation
:mod:`.batch`               many problems at once: the estimators above on
                            stacks (B, N, 3), one RotationBatch
:mod:`.batch_kernels`       their batched plain iterations and final checks
:mod:`.pose_batch`          :func:`pose_ml` on stacks, one PoseBatch
==========================  ==================================================

The modules are imported by name (``from gtsam_rotfit.estimators import fns``
gives the module; the functions are ``gtsam_rotfit.fns`` and so on), so this
``__init__`` re-exports nothing: a function named like its module would hide it.
"""
