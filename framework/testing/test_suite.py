"""The flatres property suite, collected by ``pytest --pyargs flatres.testing`` and by
``pytest -p flatres.testing --flatres-system NAME``: one test per registered system and property
(:mod:`flatres.testing.plugin` parametrizes ``flatres_case``)."""


def test_property(flatres_case):
    """The property of :data:`flatres.testing.properties.PROPERTIES` named in the test id holds for the system."""
    flatres_case.run()
