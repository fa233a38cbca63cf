"""Robot backends (CRTK vocabulary) and the REMS kinematic model (:mod:`.kinematics`)."""
