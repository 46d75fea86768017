"""What a browser sees, through viser: the streamed mesh (:mod:`.mesh`), what is drawn over
it (:mod:`.overlays`), the control panel (:mod:`.panel`), its plots (:mod:`.plots`), the
camera (:mod:`.camera`) and one session's view wiring them (:mod:`.view`)."""

#: the frame every tissue node hangs under ("follow" moves it) and the surface mesh
ROOT_NAME = "/tissue"
MESH_NAME = ROOT_NAME + "/surface"
