"""The HiL link's CAN layout (``hil/ecoacc.dbc``) and its E2E protection, for the Python
plant and the generated C alike."""
