import pytest

from xneuron_cli.errors import XNeuronError
from xneuron_cli.neurons import flat_index, neuron_names


def test_names_and_flat_indices_round_trip():
    sizes = [3, 2]
    assert neuron_names(sizes) == ["0:0", "0:1", "0:2", "1:0", "1:1"]
    for k, name in enumerate(neuron_names(sizes)):
        assert flat_index(name, sizes) == k
        assert neuron_names(sizes)[flat_index(name, sizes)] == name


@pytest.mark.parametrize("name, message", [("3", "of the form L:i"), ("1:2", "does not exist"), ("2:0", "does not exist")])
def test_bad_names(name, message):
    with pytest.raises(XNeuronError, match=message):
        flat_index(name, [3, 2])
