"""Public zoo: spiking architectures reconstructed from public sources.

``CASES`` is the explicit registry (no filesystem scanning): one :class:`ZooCase` per
architecture, with the source repository and path, the per-sample input shape, the weight
gain (:func:`.common.scale_weights`) and the timesteps. :mod:`.runner` runs a case through
every target; ``python benchmarks/zoo.py`` prints the table.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import (dense_fallback, lava_dl, mobilenet_thresholds, sinabs_examples,
               snntorch_neurons, snntorch_tutorials, spikingjelly_models, tet_vgg,
               torch_coverage)


@dataclass(frozen=True)
class ZooCase:
    name: str
    cls: type
    source: str            # repository/path
    input_shape: tuple
    gain: float = 3.0
    timesteps: int = 4
    loop: bool = False     # the forward loops over `timesteps` steps (snnTorch tutorial form)


CASES: list[ZooCase] = [
    ZooCase("snntorch-tutorial5-fcn", snntorch_tutorials.Tutorial5FCN,
            "jeshraghian/snntorch docs/tutorials/tutorial_5.rst", (64,), 4.0),
    ZooCase("snntorch-tutorial6-csnn", snntorch_tutorials.Tutorial6CSNN,
            "jeshraghian/snntorch docs/tutorials/tutorial_6.rst", (1, 16, 16), 4.0),
    ZooCase("snntorch-tutorial7-nmnist", snntorch_tutorials.Tutorial7NMNIST,
            "jeshraghian/snntorch docs/tutorials/tutorial_7.rst", (2, 16, 16), 4.0),
    ZooCase("snntorch-quickstart", snntorch_tutorials.Quickstart,
            "jeshraghian/snntorch docs/quickstart.rst", (1, 8, 8), 4.0),
    ZooCase("spikingjelly-plif-mnist", spikingjelly_models.PLIFMNISTNet,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/parametric_lif_net.py",
            (1, 16, 16), 4.0),
    ZooCase("spikingjelly-plif-cifar10", spikingjelly_models.PLIFCIFAR10Net,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/parametric_lif_net.py",
            (3, 16, 16), 4.0),
    ZooCase("spikingjelly-plif-dvsgesture", spikingjelly_models.PLIFDVSGestureNet,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/parametric_lif_net.py",
            (2, 32, 32), 4.0),
    ZooCase("spikingjelly-conv-fashion-mnist", spikingjelly_models.ConvFashionMNIST,
            "fangwei123456/spikingjelly spikingjelly/activation_based/examples/"
            "conv_fashion_mnist.py", (1, 16, 16), 3.0),
    ZooCase("spikingjelly-spiking-resnet18", spikingjelly_models.SpikingResNet18,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/spiking_resnet.py",
            (3, 32, 32), 3.0),
    ZooCase("spikingjelly-sew-resnet18", spikingjelly_models.SEWResNet18,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/sew_resnet.py",
            (3, 32, 32), 3.0),
    ZooCase("spikingjelly-spiking-vgg11-bn", spikingjelly_models.SpikingVGG11BN,
            "fangwei123456/spikingjelly spikingjelly/activation_based/model/spiking_vgg.py",
            (3, 32, 32), 4.0),
    ZooCase("tet-vggsnn", tet_vgg.TETVGGSNN,
            "brain-intelligence-lab/temporal_efficient_training models/VGG_models.py",
            (2, 32, 32), 4.0),
    ZooCase("lava-dl-pilotnet-lif", lava_dl.PilotNetLIF,
            "lava-nc/lava-dl tutorials/lava/lib/dl/netx/pilotnet_snn/benchmark.ipynb",
            (3, 66, 100), 4.0),
    ZooCase("sinabs-synops-snn", sinabs_examples.SinabsSynopsSNN,
            "synsense/sinabs docs/how_tos (synops_loss_snn)", (1, 28, 28), 3.0),
    ZooCase("sinabs-weight-transfer-cnn", sinabs_examples.SinabsWeightTransferCNN,
            "synsense/sinabs docs/tutorials/weight_transfer_mnist.ipynb", (1, 28, 28), 3.0),
    ZooCase("snntorch-synaptic-doc", snntorch_neurons.SynapticDocNet,
            "jeshraghian/snntorch snntorch/_neurons/synaptic.py", (32,), 4.0, 6),
    ZooCase("snntorch-rleaky-doc", snntorch_neurons.RLeakyDocNet,
            "jeshraghian/snntorch snntorch/_neurons/rleaky.py", (32,), 4.0, 6),
    ZooCase("snntorch-rsynaptic-doc", snntorch_neurons.RSynapticDocNet,
            "jeshraghian/snntorch snntorch/_neurons/rsynaptic.py", (32,), 4.0, 6),
    ZooCase("snntorch-conv-rleaky", snntorch_neurons.ConvRLeakyNet,
            "jeshraghian/snntorch snntorch/_neurons/rleaky.py", (2, 8, 8), 4.0, 6),
    ZooCase("nir-paper-braille-rsnn", snntorch_neurons.NIRPaperBrailleRSNN,
            "neuromorphs/NIR paper/03_rnn/export_snntorch.py", (12,), 4.0, 6),
    ZooCase("nir-paper-scnn", snntorch_neurons.NIRPaperSCNN,
            "neuromorphs/NIR paper/02_cnn/mnist_sinabs_to_nir.py", (2, 34, 34), 4.0, 6),
    ZooCase("snntorch-tutorial5-loop", torch_coverage.Tutorial5Loop,
            "jeshraghian/snntorch docs/tutorials/tutorial_5.rst", (64,), 4.0,
            torch_coverage.NUM_STEPS, loop=True),
    ZooCase("snntorch-lapicque-doc", torch_coverage.LapicqueDocNet,
            "jeshraghian/snntorch snntorch/_neurons/lapicque.py", (32,), 4.0,
            torch_coverage.NUM_STEPS, loop=True),
    ZooCase("snntorch-synaptic-loop", torch_coverage.SynapticLoop,
            "jeshraghian/snntorch snntorch/_neurons/synaptic.py", (32,), 4.0,
            torch_coverage.NUM_STEPS, loop=True),
    ZooCase("snntorch-alpha-doc", torch_coverage.AlphaDocNet,
            "jeshraghian/snntorch snntorch/_neurons/alpha.py", (32,), 4.0, 6),
    ZooCase("s2net-conv1d-bn1d-loop", torch_coverage.SHDConv1dBN,
            "romainzimmer/s2net models.py", (16, 16), 4.0, torch_coverage.NUM_STEPS,
            loop=True),
    ZooCase("snn-delays-mlp-bn1d-readout", torch_coverage.DelaysMLPReadout,
            "Thvnvtos/SNN-delays snn.py", (64,), 4.0, 6),
    ZooCase("snntorch-graded-spikes-csnn", torch_coverage.GradedSpikesCSNN,
            "jeshraghian/snntorch snntorch/_neurons/neurons.py", (2, 8, 8), 4.0),
    ZooCase("ems-yolo-upsample-concat-neck", torch_coverage.EMSYoloNeck,
            "BICLab/EMS-YOLO models/resnet34.yaml", (2, 16, 16), 4.0),
    ZooCase("spike-deeplab-dilated-loop", torch_coverage.SpikeDeepLab,
            "jjd1123/snntorch-implement4spike-deeplab models/snn-deeplab.py", (2, 16, 16), 4.0,
            torch_coverage.NUM_STEPS, loop=True),
    ZooCase("snntorch-quickstart-spk-mem", torch_coverage.QuickstartPair,
            "jeshraghian/snntorch docs/quickstart.rst", (1, 8, 8), 4.0),
    ZooCase("snntorch-sae-encoder", torch_coverage.SAEEncoder,
            "jeshraghian/snntorch docs/tutorials/tutorial_sae.rst", (1, 16, 16), 4.0),
    ZooCase("snntorch-synaptic-immediate-zero", torch_coverage.ImmediateZeroSynaptic,
            "jeshraghian/snntorch snntorch/_neurons/synaptic.py", (32,), 4.0, 6),
    ZooCase("snntorch-sae-full-unflatten", dense_fallback.SAEFull,
            "jeshraghian/snntorch docs/tutorials/tutorial_sae.rst", (1, 16, 16), 4.0),
    ZooCase("spike-deeplab-avgpool-3-2-1", dense_fallback.SpikeDeepLabPool3,
            "jjd1123/snntorch-implement4spike-deeplab models/snn-deeplab.py", (2, 16, 16), 4.0,
            torch_coverage.NUM_STEPS, loop=True),
    ZooCase("snntorch-mobilenet-learned-thresholds",
            mobilenet_thresholds.MobileNetLearnedThresholds,
            "snnTorch MobileNetV1 source, classes DepthwiseSeparableConv/MobileNetV1 (the "
            "code index that found it names no repository)", (2, 16, 16), 4.0),
]

#: architectures the compiler must refuse, each with the text its one-line reason must
#: contain (the first non-linear operation): refused correctly is their expected result
REFUSALS: list[tuple[ZooCase, str]] = [
    (ZooCase("spikformer-ssa-block", torch_coverage.SpikformerSSA,
             "fangwei123456/spikingjelly docs/source/tutorials/en/spikformer.rst", (32,), 4.0),
     "product"),
]
