"""The Asset Administration Shell (IEC 63278) of each farm: built with the Eclipse BaSyx
Python SDK (:mod:`.build`), written as AASX, JSON or XML and read back for onboarding
(:mod:`.package`), and served by the cloud as the IDTA Part 2 read profiles (:mod:`.api`,
at ``/api/v3.0``). docs/aas.md describes the submodels, the semantic IDs and the API."""
