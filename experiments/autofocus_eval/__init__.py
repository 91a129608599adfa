"""The autofocus evaluation: an independent scene generator (`generator.make_scene`), the depth-of-field
criterion (`metrics`), the experiment (`run.run`) and a contact sheet of scenes (`preview`)."""
